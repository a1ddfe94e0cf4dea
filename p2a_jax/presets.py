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
            "pos_kp": (1.9539227485656738, 1.9053447246551514, 4.392268657684326),
            "pos_ki": (0.024818770587444305, 0.024797683581709862, 0.05799609050154686),
            "pos_kd": (0.2428814321756363, 0.2523082494735718, 0.1163424551486969),
            "vel_kp": (4.653712272644043, 4.806694030761719, 5.854727745056152),
            "vel_ki": (0.045167647302150726, 0.04366467893123627, 0.057644739747047424),
            "vel_kd": (0.12751394510269165, 0.13013015687465668, 0.11218158900737762),
        },
        {
            "pos_kp": (0.9455484747886658, 0.8257098197937012, 1.5),
            "pos_ki": (0.019208192825317383, 0.016483603045344353, 0.04712924361228943),
            "pos_kd": (0.09787148982286453, 0.09999999403953552, 0.046809278428554535),
            "vel_kp": (1.9544847011566162, 2.0, 2.0),
            "vel_ki": (0.02558881789445877, 0.016073348000645638, 0.047408297657966614),
            "vel_kd": (0.06675423681735992, 0.07590451836585999, 0.0609985888004303),
        },
    ),
}
