"""Gain presets shipped with the package, as data in code (no file to find after installation).

TUNED is the preset `Gains.tuned()` returns and `p2a fly` flies by default. It is the gains.json
that `p2a tune --out runs/preset` writes with its default settings (the command and its measured
figures are in docs/tuning.md); re-made presets are pasted here, value for value.
"""

from __future__ import annotations

#: {gain name: (x, y, z)} in control.GAIN_NAMES order (float32 values, written exactly).
TUNED = {
    "pos_kp": (1.258497953414917, 1.385370135307312, 4.4536590576171875),
    "pos_ki": (0.07591885328292847, 0.05149753391742706, 0.09924223273992538),
    "pos_kd": (0.1746852695941925, 0.20460782945156097, 0.09627492725849152),
    "vel_kp": (3.72042179107666, 3.9858763217926025, 5.920321464538574),
    "vel_ki": (0.09186486899852753, 0.09329257905483246, 0.09833957254886627),
    "vel_kd": (0.10728474706411362, 0.10498636215925217, 0.09473985433578491),
}
