"""Small pieces every stage shares: devices and meshes, the compile caches, wall-clock timing of
compiled calls, host-side keys, and up-front resource checks.

    devices      CPU cores as devices, meshes
    trace_cache  traced programs kept on disk (jax.export)
    executables  their compiled executables kept on disk, loaded ahead of use by the `p2a` program
    cache_size   the cache folder kept within a size budget (least recently used files go first)
    walltime     compile apart from run: timed compiles and calls, an in-process executable cache
    host         array work on the host that compiles nothing (numpy, then jax.device_put)
    keys         PRNG keys derived on the host, each derivation one kept program
    resources    refuse requests that cannot fit this machine before any work starts
"""
