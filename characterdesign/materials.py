"""Base materials and the Neo-Hookean energy densities of eq. 1.

Parameters mean exactly what they mean in the paper's eq. 1,

    Psi(F) = mu (tr C - 3) + kappa / 2 (det F - 1)^2,

so ``mu`` is *half* the small-strain shear modulus G and ``kappa`` is the bulk modulus K, both in
pascals. The densities below are the stress-free forms the package uses (see
:func:`neohookean_3d` and :func:`neohookean_2d`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

__all__ = [
    "MATERIAL_COLOURS",
    "Material",
    "MATERIALS",
    "get_material",
    "material_from_spec",
    "neohookean_3d",
    "neohookean_2d",
]

# The colours of the soft and the stiff material everywhere the package draws or writes a
# layout (renders, report, SVG, 3MF display colours), so that one material has one colour.
MATERIAL_COLOURS = ("#4a7fd0", "#9a9a9a")  # soft blue, stiff grey


@dataclass(frozen=True)
class Material:
    """An isotropic Neo-Hookean base material.

    Attributes
    ----------
    name : str
        Short name (library key or ``"custom"``).
    mu : float
        Eq. 1's mu [Pa] (half the small-strain shear modulus).
    kappa : float
        Eq. 1's kappa [Pa] (bulk modulus). Unused in 2D, where the thickness stretch comes from
        volume preservation.
    source : str
        Where the values come from.
    density : float or None
        Mass density [kg/m^3], used only by a model with gravity (``[gravity]``); None:
        unknown.
    """

    name: str
    mu: float
    kappa: float
    source: str = ""
    density: float | None = None

    def __post_init__(self) -> None:
        for field in ("mu", "kappa"):
            value = getattr(self, field)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(
                    f"material {self.name!r}: {field} must be a positive finite number in Pa, "
                    f"got {value!r}"
                )
        object.__setattr__(self, "mu", float(self.mu))
        object.__setattr__(self, "kappa", float(self.kappa))
        if self.density is not None:
            v = self.density
            if (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
                    or v <= 0):
                raise ValueError(f"material {self.name!r}: density must be None or a positive "
                                 f"finite number in kg/m^3, got {v!r}")
            object.__setattr__(self, "density", float(v))

    @property
    def shear_modulus(self) -> float:
        """Small-strain shear modulus G = 2 mu [Pa]."""
        return 2.0 * self.mu

    @property
    def youngs_modulus(self) -> float:
        """Small-strain Young's modulus E = 9 K G / (3 K + G) [Pa] (3D)."""
        g, k = self.shear_modulus, self.kappa
        return 9.0 * k * g / (3.0 * k + g)

    @property
    def poisson_ratio(self) -> float:
        """Small-strain Poisson's ratio (3K - 2G) / (2 (3K + G)) (3D)."""
        g, k = self.shear_modulus, self.kappa
        return (3.0 * k - 2.0 * g) / (2.0 * (3.0 * k + g))

    @classmethod
    def from_engineering(
        cls, name: str, youngs_modulus: float, poisson_ratio: float, source: str,
        density: float | None = None
    ) -> "Material":
        """Material from E [Pa] and Poisson's ratio: mu = G / 2, kappa = K."""
        e, nu = youngs_modulus, poisson_ratio
        g = e / (2.0 * (1.0 + nu))
        k = e / (3.0 * (1.0 - 2.0 * nu))
        return cls(name=name, mu=g / 2.0, kappa=k, source=source, density=density)


def _gent_shore_a_to_e(shore_a: float) -> float:
    """Gent's (1958) relation between Shore A hardness and Young's modulus [Pa]."""
    return 1e6 * 0.0981 * (56.0 + 7.62336 * shore_a) / (0.137505 * (254.0 - 2.54 * shore_a))


MATERIALS: dict[str, Material] = {
    # Smooth-On Dragon Skin 10 (mould silicone): technical bulletin gives a 100 % modulus of
    # 22 psi = 0.152 MPa. For Neo-Hookean uniaxial tension P = G (l - l^-2), at l = 2: G = 0.152
    # MPa / 1.75 = 0.087 MPa. Poisson's ratio 0.49 assumed (nearly incompressible rubber).
    "silicone": Material.from_engineering(
        "silicone", 2 * 0.0869e6 * (1 + 0.49), 0.49,
        "Smooth-On Dragon Skin 10 technical bulletin (100% modulus 0.152 MPa, specific gravity "
        "1.07); nu = 0.49 assumed", density=1070.0,
    ),
    # Stratasys TangoBlack+ (FLX980): datasheet Shore A 26-28; E from Gent's Shore A relation at
    # Shore A 27 (~1.0 MPa); nu = 0.49 assumed.
    "tangoblack": Material.from_engineering(
        "tangoblack", _gent_shore_a_to_e(27.0), 0.49,
        "Stratasys TangoBlack+ datasheet (Shore A 26-28, polymerized density 1.12-1.13 "
        "g/cm^3) with Gent's Shore-modulus relation; nu = 0.49 assumed", density=1125.0,
    ),
    # Stratasys VeroClear (RGD810): datasheet tensile modulus 2000-3000 MPa; midpoint 2.5 GPa;
    # nu = 0.4 typical of acrylic photopolymers.
    "veroclear": Material.from_engineering(
        "veroclear", 2.5e9, 0.4,
        "Stratasys VeroClear datasheet (tensile modulus 2000-3000 MPa, midpoint; polymerized "
        "density 1.18-1.19 g/cm^3); nu = 0.4 assumed", density=1185.0,
    ),
}


def get_material(name: str) -> Material:
    """Look up a named base material (case-insensitive)."""
    key = name.strip().lower()
    if key not in MATERIALS:
        raise ValueError(
            f"unknown material {name!r}; known materials: {', '.join(sorted(MATERIALS))}, "
            "or give {mu = ..., kappa = ...} in Pa"
        )
    return MATERIALS[key]


def material_from_spec(spec: Any, *, where: str = "material",
                       default_name: str = "custom") -> Material:
    """A material from a model-file entry: a library name or a table ``{mu = .., kappa = ..}``
    (optional ``name`` and ``source``).

    ``where`` names the entry in error messages (e.g. ``"[materials].soft"``);
    ``default_name`` is the name of a table without ``name`` (the model loader passes the
    role, ``"soft"`` or ``"stiff"``, so that two custom materials get distinct names: the
    fabrication files are named by them).
    """
    if isinstance(spec, Material):
        return spec
    if isinstance(spec, str):
        try:
            return get_material(spec)
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
    if isinstance(spec, Mapping):
        unknown = set(spec) - {"mu", "kappa", "name", "source", "density"}
        missing = {"mu", "kappa"} - set(spec)
        if unknown or missing:
            raise ValueError(
                f"{where}: a custom material needs the keys mu and kappa (in Pa), and may have "
                "name, source and density (kg/m^3)"
                + (f"; missing {sorted(missing)}" if missing else "")
                + (f"; unknown {sorted(unknown)}" if unknown else "")
            )
        try:
            return Material(
                name=str(spec.get("name", default_name)), mu=spec["mu"], kappa=spec["kappa"],
                source=str(spec.get("source", "user-defined")), density=spec.get("density"),
            )
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
    raise ValueError(
        f"{where}: expected a material name or a table {{mu = ..., kappa = ...}}, got {spec!r}"
    )


def neohookean_3d(F, mu, kappa):
    """Stress-free 3D Neo-Hookean density [Pa] (casadi or numpy expression).

    Psi = mu (J^(-2/3) tr C - 3) + kappa / 2 (J - 1)^2 with C = F^T F and J = det F. Equals eq. 1
    for volume-preserving deformations and has zero stress at F = I. Undefined (NaN) for J <= 0;
    callers guard inverted elements explicitly.
    """
    import casadi as ca

    C = ca.mtimes(F.T, F)
    J = ca.det(F)
    return mu * (J ** (-2.0 / 3.0) * ca.trace(C) - 3.0) + 0.5 * kappa * (J - 1.0) ** 2


def neohookean_2d(F, mu):
    """2D density per unit reference volume [Pa] with the thickness stretch from J3 = 1.

    With C2 = F^T F (2x2) and the thickness stretch l3 = 1 / det F, tr C = tr C2 + 1 / det C2,
    so eq. 1 becomes Psi = mu (tr C2 + 1 / det C2 - 3); the volumetric term vanishes. Zero stress
    at F = I. Multiply by the reference area and the thickness for the element energy.
    """
    import casadi as ca

    C = ca.mtimes(F.T, F)
    return mu * (ca.trace(C) + 1.0 / ca.det(C) - 3.0)
