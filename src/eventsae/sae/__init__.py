"""BatchTopK sparse autoencoders: model, training, diagnostics and SAE files.

    from eventsae.sae import BatchTopKSAE, load_sae
    sae = load_sae("<run>/sae/<site>")      # ours, a SAELens folder, or dictionary_learning's ae.pt + config.json
    z = sae.encode(x)                        # x [..., d_in] raw activations -> z [..., d_sae]
    x_hat = sae.decode(z)
"""

from eventsae.sae.config import ResolvedSAEConfig, SAEConfigError, SAETrainConfig, resolve_config
from eventsae.sae.data import SAEDataError, SiteRows
from eventsae.sae.files import SAEFormatError, load_dictionary_learning, load_sae, load_saelens, save_saelens
from eventsae.sae.model import BatchTopKSAE
from eventsae.sae.training import BatchTopKTrainer, CheckpointError, evaluate_site, train_site

__all__ = [
    "BatchTopKSAE",
    "BatchTopKTrainer",
    "CheckpointError",
    "ResolvedSAEConfig",
    "SAEConfigError",
    "SAEDataError",
    "SAEFormatError",
    "SAETrainConfig",
    "SiteRows",
    "evaluate_site",
    "load_dictionary_learning",
    "load_sae",
    "load_saelens",
    "resolve_config",
    "save_saelens",
    "train_site",
]
