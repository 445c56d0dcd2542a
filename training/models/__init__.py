"""Policy models: HTD (humanoid transformer with touch dreaming), its ablations and ACT."""

from .checkpoint import load_checkpoint as load_checkpoint
from .checkpoint import save_checkpoint as save_checkpoint
from .config import PRESETS as PRESETS
from .config import ModelConfig as ModelConfig
from .config import preset as preset
from .htd import HTD as HTD
from .htd import build_model as build_model
from .infer import Actor as Actor
from .losses import latent_loss as latent_loss
from .losses import smooth_l1_chunk as smooth_l1_chunk
from .losses import total_loss as total_loss
