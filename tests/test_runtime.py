"""ftjax.runtime.configure_cpu: the CPU set-up the CLI applies before JAX starts."""
import os
import subprocess
import sys

CODE = """
import os, ftjax.runtime
os.environ.pop("XLA_FLAGS", None)
first = ftjax.runtime.configure_cpu(2)
import jax, jax.numpy as jnp
n = len(jax.devices("cpu"))
jnp.ones(2).block_until_ready()
late = ftjax.runtime.configure_cpu(3)          # the backend exists now: nothing changes
print(first, n, late, len(jax.devices("cpu")), "xla_cpu_prefer_vector_width" in os.environ.get("XLA_FLAGS", ""))
"""


def test_configure_cpu_sets_two_devices_before_jax_starts_and_nothing_after():
    env = {k: v for k, v in os.environ.items() if k != "FTJAX_CPU_DEVICES"}
    out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, env=env, check=True)
    first, n, late, n_after, vec = out.stdout.split()
    assert (first, n, late, n_after) == ("True", "2", "False", "2")
    try:
        has_avx512 = any(line.startswith("flags") and " avx512f" in line for line in open("/proc/cpuinfo"))
    except OSError:
        has_avx512 = False
    assert vec == str(has_avx512)      # 512-bit vectors asked for exactly on AVX-512 CPUs
