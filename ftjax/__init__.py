"""ftjax: JAX-native ForestTrav (lidar-only 3D traversability in dense vegetation).

Importing ftjax enables JAX's float64 support: OHM walks rays and evaluates the NDT likelihoods in double
precision, and bit-parity with OHM needs the same. Every ftjax array that should be 32-bit (stored map layers,
network parameters and activations) is created with an explicit float32 dtype, so this does not change them.
"""
import jax

jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"
