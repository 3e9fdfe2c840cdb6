"""The SEM network (Structured Epipolar Matcher, CVPR 2023).

``from sem_sfm.model import SEM``; ``SEM.from_preset("paper" | "cpu")``, ``SEM.from_checkpoint(path)``,
``model({"image0": (B,1,H,W), "image1": (B,1,H,W)}) -> dict`` (see :meth:`SEM.forward` for the
full output contract). Modules: ``backbone`` (deepened ResNet-18 FPN), ``position`` (sine
encoding), ``transformer`` (linear/vanilla layers), ``structured`` (anchors, structured features),
``fundamental`` (batched robust F), ``epipolar`` (band masks, epipolar attention, banded dual
softmax), ``fine`` (LoFTR refinement), ``sem`` (the whole), ``checkpoint`` (save/load), ``config``.
"""

from .config import SEM_PRESETS, SEMConfig, get_config
from .sem import SEM, load_checkpoint

__all__ = ["SEM", "SEMConfig", "SEM_PRESETS", "get_config", "load_checkpoint"]
