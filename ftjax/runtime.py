"""Process-wide JAX settings for the CPU that ftjax's entry points (the CLI, scripts, tests, notebooks) choose, and
a library user may choose too. Importing ftjax never applies them by itself."""
from __future__ import annotations

import os


def _has_avx512() -> bool:
    try:
        with open("/proc/cpuinfo") as f:
            return any(line.startswith("flags") and " avx512f" in line for line in f)
    except OSError:
        return False


def configure_cpu(devices: int | None = None) -> bool:
    """Set up JAX's CPU backend for ftjax's mapper; call before the first JAX operation.

    - devices (default: the usable cores, at most 2; FTJAX_CPU_DEVICES overrides): the CPU device count. The
      mapper walks rays on the second device while it updates the map on the first
      (`ftjax.mapping.api.helper_device`); XLA:CPU runs one device's programs one after another. Arrays and
      jitted functions still default to device 0, so other code is unaffected unless it spreads work over
      `jax.devices()` itself.
    - On a CPU with AVX-512, XLA is asked for 512-bit vectors (`--xla_cpu_prefer_vector_width=512`; its default
      is 256): the ray walk's loop runs ~13 % faster. Vector width does not change IEEE results.
    Settings the user made already (XLA_FLAGS naming the same flags) are kept. Returns False, changing nothing,
    when JAX's backend exists already.
    """
    import jax

    env = os.environ.get("FTJAX_CPU_DEVICES")
    if env:
        devices = int(env)
    if devices is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        devices = min(2, cores)
    flags = os.environ.get("XLA_FLAGS", "")
    try:
        if "xla_force_host_platform_device_count" not in flags:
            jax.config.update("jax_num_cpu_devices", int(devices))
    except RuntimeError:   # the CPU backend exists already
        return False
    if "xla_cpu_prefer_vector_width" not in flags and _has_avx512():
        os.environ["XLA_FLAGS"] = (flags + " --xla_cpu_prefer_vector_width=512").strip()
    return True
