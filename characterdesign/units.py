"""Length units of models and designs (no heavy imports: the servo controller reads it too)."""

__all__ = ["UNIT_TO_METRE"]

# A model's `unit` (model.toml) and a design.json's `unit`: metres per unit.
UNIT_TO_METRE = {"m": 1.0, "dm": 0.1, "cm": 1e-2, "mm": 1e-3, "um": 1e-6, "in": 0.0254}
