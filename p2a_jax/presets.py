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
            "pos_kp": (1.9533295631408691, 1.91364324092865, 4.369431495666504),
            "pos_ki": (0.0248880498111248, 0.02656109258532524, 0.05771426856517792),
            "pos_kd": (0.36416053771972656, 0.3772508502006531, 0.11587009578943253),
            "vel_kp": (4.661003112792969, 4.829012870788574, 5.8256635665893555),
            "vel_ki": (0.04607323929667473, 0.042636603116989136, 0.057363834232091904),
            "vel_kd": (0.12716543674468994, 0.1293008029460907, 0.11249852180480957),
        },
        {
            "pos_kp": (0.8954523801803589, 0.9316781759262085, 1.5),
            "pos_ki": (0.022739510983228683, 0.015113303437829018, 0.04478161782026291),
            "pos_kd": (0.09566155076026917, 0.09999999403953552, 0.0409005731344223),
            "vel_kp": (1.8749802112579346, 1.9783180952072144, 2.0),
            "vel_ki": (0.02434465102851391, 0.019016385078430176, 0.04709251597523689),
            "vel_kd": (0.06468183547258377, 0.06840585917234421, 0.06216081976890564),
        },
    ),
}
