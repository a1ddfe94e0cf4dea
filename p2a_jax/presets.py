"""Gain presets shipped with the package, as data in code (no file to find after installation).

TUNED is the preset `Gains.tuned()` returns and `p2a fly` flies by default: the gains.json that
`p2a tune --out runs/preset` writes with its default settings, a two-row control.GainSchedule on
the "tilt" variable (the command and its measured figures are in docs/tuning.md). Re-made
presets are pasted here, value for value.
"""

from __future__ import annotations

#: {"variable", "knots", "rows": ({gain name: (x, y, z)}, ...)} in GainSchedule.to_dict's layout,
#: the rows in control.GAIN_NAMES order (float32 values, written exactly).
TUNED = {
    "variable": "tilt",
    "knots": (0.0, 0.6000000238418579),
    "rows": (
        {
            "pos_kp": (2.183457374572754, 2.161734104156494, 4.304494380950928),
            "pos_ki": (0.031394995748996735, 0.038866013288497925, 0.05683060362935066),
            "pos_kd": (0.2349092662334442, 0.24299229681491852, 0.11515742540359497),
            "vel_kp": (4.57526969909668, 4.669164180755615, 5.738316535949707),
            "vel_ki": (0.04904089495539665, 0.04759647697210312, 0.05633069947361946),
            "vel_kd": (0.12284978479146957, 0.12446960061788559, 0.1106153279542923),
        },
        {
            "pos_kp": (0.8936793804168701, 0.9759907126426697, 1.5),
            "pos_ki": (0.022699788212776184, 0.026747869327664375, 0.0469374917447567),
            "pos_kd": (0.09703053534030914, 0.097726009786129, 0.0539107471704483),
            "vel_kp": (1.9419864416122437, 1.98921799659729, 2.0),
            "vel_ki": (0.03284870460629463, 0.031395528465509415, 0.04701019823551178),
            "vel_kd": (0.06347765028476715, 0.0587487556040287, 0.05380132049322128),
        },
    ),
}
