"""Gain presets shipped with the package, as data in code (no file to find after installation).

TUNED is the preset `Gains.tuned()` returns and `p2a fly` flies by default: the gains.json that
`p2a tune --out runs/preset` writes with its default settings, a two-row control.GainSchedule on
the "tracking" variable (the command and its measured figures are in docs/tuning.md). Re-made
presets are pasted here, value for value.
"""

from __future__ import annotations

#: {"variable", "knots", "rows": ({gain name: (x, y, z)}, ...)} in GainSchedule.to_dict's layout,
#: the rows in control.GAIN_NAMES order (float32 values, written exactly).
TUNED = {
    "variable": "tracking",
    "knots": (0.0, 0.6000000238418579),
    "rows": (
        {
            "pos_kp": (1.8656405210494995, 1.7921348810195923, 4.3031816482543945),
            "pos_ki": (0.02553722634911537, 0.02646629698574543, 0.057559385895729065),
            "pos_kd": (0.23159044981002808, 0.2137126624584198, 0.10194813460111618),
            "vel_kp": (4.479879379272461, 4.676069736480713, 5.738744735717773),
            "vel_ki": (0.04534070938825607, 0.04379064962267876, 0.05718424171209335),
            "vel_kd": (0.12600183486938477, 0.1111394539475441, 0.11039696633815765),
        },
        {
            "pos_kp": (0.8553057909011841, 0.7803868651390076, 2.259636163711548),
            "pos_ki": (0.01863192208111286, 0.014853579923510551, 0.042052365839481354),
            "pos_kd": (0.11533091217279434, 0.11394153535366058, 0.04696354269981384),
            "vel_kp": (1.9597909450531006, 2.0814366340637207, 2.9629409313201904),
            "vel_ki": (0.02303508296608925, 0.015295647084712982, 0.04202520102262497),
            "vel_kd": (0.06467585265636444, 0.060738399624824524, 0.07548712193965912),
        },
    ),
}
