"""Process-wide JAX settings that ftjax's entry points (the CLI, scripts, notebooks) choose, and a library user
may choose too. Importing ftjax never applies them by itself."""
from __future__ import annotations

import os

import jax


def set_cpu_devices(n: int | None = None) -> bool:
    """Give JAX's CPU backend n devices (default: the number of usable cores, at most 2), so that the mapper walks
    rays on one while it updates the map on the other (`ftjax.mapping.api.helper_device`). XLA:CPU runs a
    device's ops one after another, mostly on one core: on a 2-core machine this is ~1.5x faster mapping.

    Arrays and jitted functions still default to device 0, so other code is unaffected unless it spreads work
    over `jax.devices()` itself. Must run before JAX creates its CPU backend (before the first JAX operation);
    returns False, changing nothing, when it is too late or the count is already set (XLA_FLAGS'
    --xla_force_host_platform_device_count). FTJAX_CPU_DEVICES overrides n.
    """
    env = os.environ.get("FTJAX_CPU_DEVICES")
    if env:
        n = int(env)
    if n is None:
        n = min(2, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return False
    try:
        jax.config.update("jax_num_cpu_devices", int(n))
    except RuntimeError:   # the CPU backend exists already
        return False
    return True
