"""unildr_lab: Uni-LaDiR (latent diffusion reasoning in one shared latent space) at toy scale.

Importing the package sets Hugging Face offline defaults (``HF_HUB_OFFLINE=1``,
``TRANSFORMERS_OFFLINE=1``) unless the user set them: nothing in the kit reaches the network.
"""

import os as _os

for _var in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE", "HF_DATASETS_OFFLINE"):
    _os.environ.setdefault(_var, "1")

__version__ = "0.1.0"

from .config import UniLaDiRConfig  # noqa: E402
from .model import LossTerms, UniLaDiR  # noqa: E402
from .sampler import Generation  # noqa: E402

__all__ = ["Generation", "LossTerms", "UniLaDiR", "UniLaDiRConfig", "__version__"]
