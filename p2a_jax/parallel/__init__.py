"""Parallel sweeps: maps sharded over devices, gain and seed sweeps, and the multi-process runtime
(jax.distributed) with its process launcher.

    sweep        sharded_map, gain grids and sweep_gains
    distributed  one sweep over several processes (jax.distributed)
    launcher     local processes of one run, and the coordinator check before joining
    grid         one axis of a gain grid (numpy only: the command line parses it)
"""
