"""vertiplan.models: SWAE, VertiCoder and heads, E2E / TAL / WM-VCT baselines, training, checkpoints."""
