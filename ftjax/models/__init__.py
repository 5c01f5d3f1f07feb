"""ForestTrav's sparse U-Nets and ensembles."""
from ftjax.models.ensemble import Ensemble, combine, ensemble_probs, forward, init_ensemble
from ftjax.models.unet import UNet, UNetConfig, count_params, layer_channels

__all__ = ["Ensemble", "UNet", "UNetConfig", "combine", "count_params", "ensemble_probs", "forward",
           "init_ensemble", "layer_channels"]
