"""Flight: the Tello quadrotor, its cascaded PID, the one rollout step and its scan, the
disturbance model, robust re-flights and recovery.

    config         the settings without JAX: FlightConfig, RobustConfig, the gains' names
    quadrotor      rigid-body dynamics of the Tello (state, step)
    gains          the 18 tunable gains and their schedules
    inner_loop     the cascade's fixed parameters, its memory and what a step reports
    control        the cascaded PID's step with its inner loop (gathers the controller's API)
    presets        the shipped gain presets
    reference      references sampled at the control period (arrays, splines, course CSVs)
    rollout_config RolloutConfig, compiler options, open_world
    loop           the closed-loop flight step and its lax.scan
    log            the flight log, metrics and their accumulator (make_rollout, make_evaluate)
    gain_batches   many gain sets in one compiled call (fly_batch)
    rollout        gathers the rollout's public API
    disturbance    the randomised disturbance model
    robust         randomised re-flights of a candidate and their safe fraction
    recovery       recovery from a diverging flight
"""
