"""The caches (pipeline checkpoints, sweep runs) are keyed by the code that computed them: the
package's source digest and each stage's resolved config dataclass (code defaults included),
not only the version number and the model.toml table.

The model is the 40 x 8 mm bar of 32 triangles posed by two planted pins (tests/conftest.py);
stage 1 picks 1-3 pins, stage 3 lays out two materials (about a second per design)."""

import dataclasses
import hashlib
from pathlib import Path

import pytest
from conftest import pinned_bar_toml, write_pinned_bar_model

from characterdesign import pipeline, stages
from characterdesign.io import load_model
from characterdesign.pipeline import code_digest, design_model, stage_key

MODEL_TOML = pinned_bar_toml("keybar", '"actuation", "materials"')


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    return write_pinned_bar_model(tmp_path_factory.mktemp("keys") / "keybar", MODEL_TOML)


def _with_default(monkeypatch, name: str, **defaults):
    """Replace ``stages.NAME`` by a subclass whose fields have other code defaults (as an
    edited stages.py would)."""
    base = getattr(stages, name)
    ns = {"__annotations__": {k: type(v) for k, v in defaults.items()}, **defaults}
    monkeypatch.setattr(stages, name, dataclasses.dataclass(frozen=True)(type(name, (base,), ns)))


def test_code_digest_is_of_the_package_source():
    root = Path(pipeline.__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(p.relative_to(root).as_posix().encode() + b"\0")
        h.update(hashlib.sha256(p.read_bytes()).digest())
    assert code_digest() == h.hexdigest()[:20]
    assert code_digest() is code_digest()  # computed once per process


def test_stage_key_covers_the_code_and_the_config_defaults(model_dir, monkeypatch):
    m = load_model(model_dir)
    k1 = stage_key(m, "ipopt-gn", {}, ["actuation"])
    k3 = stage_key(m, "ipopt", {}, ["actuation", "materials"])
    assert stage_key(m, "ipopt-gn", {}, ["actuation"]) == k1
    with monkeypatch.context() as mp:
        mp.setattr(pipeline, "code_digest", lambda: "0" * 20)  # other source, same version
        assert stage_key(m, "ipopt-gn", {}, ["actuation"]) != k1
    with monkeypatch.context() as mp:
        _with_default(mp, "Stage3Config", k_soft=2e-5)  # model.toml has no [stage3]
        assert stage_key(m, "ipopt", {}, ["actuation", "materials"]) != k3
        assert stage_key(m, "ipopt-gn", {}, ["actuation"]) == k1  # stage 1 does not use it
    with monkeypatch.context() as mp:
        _with_default(mp, "Stage1Config", prune_factor=2.0)
        assert stage_key(m, "ipopt-gn", {}, ["actuation"]) != k1
        assert stage_key(m, "ipopt", {}, ["actuation", "materials"]) != k3


def test_checkpoints_of_other_code_or_defaults_are_not_restored(model_dir, tmp_path,
                                                                 monkeypatch):
    out = tmp_path / "out"
    m = load_model(model_dir)

    def restored():
        return [s.restored for s in design_model(m, checkpoint_dir=out).stages]

    assert restored() == [False, False]
    assert restored() == [True, True]
    monkeypatch.setattr(pipeline, "code_digest", lambda: "0" * 20)
    assert restored() == [False, False]  # the same version number, other source
    assert restored() == [True, True]
    _with_default(monkeypatch, "Stage3Config", k_soft=2e-5)
    assert restored() == [True, False]  # stage 1 is the same; stage 3's default changed
    assert restored() == [True, True]


def test_sweep_run_keys_cover_the_code(model_dir, monkeypatch):
    from characterdesign.sweep import model_hash, run_key

    h = model_hash(model_dir)
    ov = {"stage3.k_smooth": 0.1}
    key = run_key(h, ov)
    assert run_key(h, ov, code=code_digest()) == key
    assert run_key(h, ov, code="0" * 20) != key
    monkeypatch.setattr(pipeline, "code_digest", lambda: "0" * 20)
    assert run_key(h, ov) != key
