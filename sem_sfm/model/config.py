"""Configuration of the SEM network: one frozen dataclass, presets ``paper`` and ``cpu``.

Both presets run the same code path; they differ only in sizes. Every field has a comment; the
resolutions of the paper's ambiguities (``shared/design/sem_model.md``) are recorded next to the
field they concern, tagged ``[R1]`` .. ``[R6]`` as numbered in that document.

Units: ``band_half_width`` is in 1/8-grid cells [R1]; every other length is in input-image pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..config import Presets


@dataclass(frozen=True)
class SEMConfig:
    # ---- backbone: deepened ResNet-18 FPN (LoFTR's ResNetFPN_8_2 plus stages at 1/16 and 1/32) ----
    initial_dim: int = 128  # channels of the 7x7 stride-2 stem
    # channels of the five ResNet stages at strides 2, 4, 8, 16, 32 (two BasicBlocks each).
    # The FPN outputs: 1/32 map with block_dims[4] channels (global tokens), 1/8 map with
    # block_dims[2] channels (= d_model, coarse tokens), 1/2 map with block_dims[0] (fine).
    block_dims: tuple[int, int, int, int, int] = (128, 196, 256, 256, 256)
    nhead: int = 8  # attention heads of every transformer layer (coarse, global and fine)
    # "resnet_fpn" (the above, trained with SEM) or a frozen MegaDepth-trained ALIKED encoder with trainable
    # adapters to block_dims[4] / [2] / [0] channels (sem_sfm/model/aliked.py; "aliked-n16rot" was trained with
    # in-plane rotation); initial_dim, block_dims[1] and block_dims[3] are then unused
    backbone: str = "resnet_fpn"
    # ALIKED backbones: whether training fine-tunes the encoder too (the trainer sets it from
    # TrainConfig.encoder_lr_scale, so a checkpoint records it); no effect at inference
    backbone_trainable: bool = False

    # ---- multi-level interaction (paper Sec. 3.2, Eq. 1) ----
    # cross-scale fusion f32 += Conv1x1(Down(f8)), f8 += Conv1x1(Up(f32)) also after the attention
    # of every iteration (the paper: "after updating features between different scales"), with
    # weights of its own per iteration; False = only once, after the initial layers.
    fuse_scales_each_iteration: bool = True

    # ---- iterative epipolar coarse matching (paper Sec. 3.2-3.4) ----
    num_iterations: int = 4  # T: epipolar iterations after the initial global matching M_0
    share_iteration_weights: bool = False  # [R6] one set of per-iteration layers shared by all t
    temperature: float = 0.1  # dual-softmax temperature; similarities are <f0, f1> / C / temperature
    sigma_h: float = 0.5  # confidence threshold of anchors and of the points F is estimated from
    num_anchors: int = 32  # N_A anchors of the structured feature (paper: 32) [R4]
    band_half_width: float = 10.0  # s0 in 1/8-grid cells (10 cells = 80 px at full resolution) [R1]
    # [R2] F is an uncalibrated fundamental matrix (x1^T F x0 = 0, input pixels, pixel-centre origin)
    fundamental_threshold: float = 8.0  # Sampson inlier threshold in input pixels (one coarse cell)
    fundamental_hypotheses: int = 256  # RANSAC hypotheses per pair (batched in torch)
    max_fundamental_points: int = 2048  # the most confident pairs kept per image pair for F / anchors
    # [R3] fall back to global attention/matching for a pair when: fewer confident pairs than
    # min_confident, fewer inliers than min_inliers, inlier ratio < min_inlier_ratio, or a degenerate
    # solve. Every fallback is counted in the output ``fallbacks``.
    min_confident: int = 16
    min_inliers: int = 8
    min_inlier_ratio: float = 0.3
    # inference only (no effect in training or with ground truth): a pair whose M_0 has fewer than this many
    # confident pairs (mutual NN, conf > sigma_h; ``num_confident`` at t = 0) ends after M_0 with no matches
    # (no epipolar iteration, no fine stage; counted as ``early_exit`` in the output's ``fallbacks``). Such a pair
    # shares too little for geometric verification, and its epipolar iterations are most of a pair's time.
    # 0 = off. The pipeline's value (sem_sfm.match.MatchConfig.exit_confident) is calibrated on the val split.
    exit_confident: int = 0
    # what a fallback pair's 1/8 cross attention is: "linear" = a LoFTR linear cross layer of its own
    # per iteration (cheap, global); "vanilla" = the epipolar layer with every key in its band (dense
    # softmax attention, O(L*S)); matching always falls back to the dense dual softmax.
    fallback_attention: str = "linear"

    # ---- coarse matches handed to the refinement (LoFTR) ----
    coarse_threshold: float = 0.2  # confidence threshold of the final coarse matches
    border_rm: int = 2  # coarse cells removed at each border of the (unpadded) image
    max_train_fine_matches: int = 4096  # training: at most this many GT matches per batch are refined

    # ---- fine refinement (LoFTR): windows on the 1/2 map, one self+cross linear layer ----
    fine_window: int = 5  # window side at 1/2 resolution (odd); offsets span +-(w//2)*2 input pixels
    fine_concat_coarse: bool = True  # merge the projected coarse feature into each window (LoFTR)


#: the backbones SEMConfig.backbone may name
BACKBONES = ("resnet_fpn", "aliked-n16", "aliked-n16rot")


def _validate(conf: SEMConfig) -> SEMConfig:
    from ..config import ConfigError

    if len(conf.block_dims) != 5:
        raise ConfigError("SEMConfig.block_dims needs 5 values (strides 2, 4, 8, 16, 32)")
    for name, d in (("block_dims[2]", conf.block_dims[2]), ("block_dims[4]", conf.block_dims[4]),
                    ("block_dims[0]", conf.block_dims[0])):
        if d % conf.nhead:
            raise ConfigError(f"SEMConfig.{name}={d} must be divisible by nhead={conf.nhead}")
        if d % 4:
            raise ConfigError(f"SEMConfig.{name}={d} must be divisible by 4 (sine positional encoding)")
    if conf.backbone not in BACKBONES:
        raise ConfigError(f"SEMConfig.backbone must be one of {', '.join(BACKBONES)}, got {conf.backbone!r}")
    if conf.num_iterations < 0:
        raise ConfigError("SEMConfig.num_iterations must be >= 0")
    if conf.exit_confident < 0:
        raise ConfigError("SEMConfig.exit_confident must be >= 0")
    if conf.fine_window % 2 != 1 or conf.fine_window < 3:
        raise ConfigError("SEMConfig.fine_window must be odd and >= 3")
    if conf.fallback_attention not in ("linear", "vanilla"):
        raise ConfigError("SEMConfig.fallback_attention must be 'linear' or 'vanilla'")
    if not 0 < conf.coarse_threshold < 1 or not 0 < conf.sigma_h < 1:
        raise ConfigError("SEMConfig.coarse_threshold and sigma_h must lie in (0, 1)")
    return conf


# cpu: narrower backbone (its 1/2-resolution stages dominate on CPUs), 96-d coarse tokens and one epipolar
# iteration (M_0 global, M_1 in the band): each matching pass costs O(L*S)
_CPU = {
    "initial_dim": 24,
    "block_dims": [24, 48, 96, 128, 128],
    "nhead": 4,
    "num_iterations": 1,
    "num_anchors": 32,
    "fundamental_hypotheses": 128,
    "max_fundamental_points": 1024,
}

# The paper's sizes (trained at 832x832) and a small preset for 2-core CPU machines.
SEM_PRESETS = Presets(
    SEMConfig,
    {
        "paper": {},
        "cpu": _CPU,
        # cpu-b: the architecture of the shipped weights (sem_sfm/weights/default.pt, training track b): the
        # cpu preset as it was before it was made lighter for speed, i.e. a 32-d stem and two epipolar
        # iterations. Kept so that the documented training command rebuilds exactly that network.
        "cpu-b": {**_CPU, "initial_dim": 32, "block_dims": [32, 64, 96, 128, 128], "num_iterations": 2},
        # issue 15's third track: cpu-b's matching layers on the frozen rotation-trained ALIKED encoder (MegaDepth)
        "cpu-b-aliked": {**_CPU, "initial_dim": 32, "block_dims": [32, 64, 96, 128, 128], "num_iterations": 2,
                         "backbone": "aliked-n16rot"},
    },
)


def get_config(name: str = "paper", overrides: dict | None = None) -> SEMConfig:
    """The preset ``name`` with ``overrides`` applied (strict: unknown keys raise ConfigError)."""
    return _validate(SEM_PRESETS.get_conf(name, overrides))
