"""MOBC: the Multi-modal Online Behaviour Cloning network (paper section III-C-1, Fig. 4).

Structure (and the choices we made where the paper is vague):

* **State encoder.**
  - *Visual branch*: one backbone shared by the three views. ``tiny`` (default, ours) is a
    5-layer strided CNN on 72 x 128 inputs, fast on CPU; ``resnet18`` is a built-in ResNet-18
    (BasicBlocks 2-2-2-2, no torchvision needed) for the paper's backbone ablation; ``timm:<name>``
    uses any timm model (optional extra ``[timm]``; pretrained weights when the user has them).
    Images are resized to ``image_hw`` inside the model.
  - *Motion branch*: a 1-D CNN over the window's motion-state history. The stored state has
    12 fields (``sim.vocab.MOTION_FIELDS``); the model reads a route-relative subset chosen by
    ``motion_inputs``. World ``x``, ``y``, ``heading`` and the arc length ``s`` are never read,
    so the model cannot memorise routes by position and a horizontal flip (which leaves those
    unchanged) stays a consistent mirror of the scene.

    - ``"pose"`` (default): speed and heading error (the window gives their rates). Two
      deliberate deviations from the spec's state, both causal confusion (de Haan et al. 2019)
      we measured here. (1) The previous control signals: with them behaviour cloning learns
      to repeat its last action ("copycat", Wen et al. 2020; accel and yaw rate are the
      previous throttle/brake and steer in other units). (2) The lateral offset: the expert's
      pure pursuit cuts corners, so in its drives the offset *follows* the steer through the
      curvature (correlation +0.98 on clean D_Init), and a model fed it learns positive
      feedback. pi_0s fed either left the road of ``tiny-01`` within 3 s; with ``"pose"`` a
      6000-sample pi_0 drove it at DS 64. Lateral position comes from the cameras instead.
    - ``"full"``: the spec's set: speed, accel, lateral, heading_error, yaw_rate and the current
      steer, throttle and brake (for the ablation).
  - *Fusion*: each view feature and the motion feature are projected to ``d_model``; the state
    token of camera c at frame t is ``proj(vis_c^t) + proj(mot^t)`` (fusion by addition).
* **Temporal model.** The 3 x window state tokens plus one learnable **action token**, with a
  learned pose embedding (which camera) and temporal embedding (which frame), through
  ``layers`` (4) pre-norm Transformer encoder layers.
* **Heads** on the action token: steering (tanh), throttle and brake (sigmoid) regression; a
  brake logit (the brake *decision*: when it fires the regressed brake is applied and throttle
  is 0, so the policy can brake gently as well as hard); a takeover logit giving P_to = sigmoid(logit).
* **Ablations.** ``no_state_encoder``: no CNNs; each view is average-pooled to 9 x 16 and its
  pixels, and the raw motion history, go straight through a linear projection to the tokens.
  ``no_transformer``: the tokens are concatenated and go through a 3-layer MLP instead.

``forward(batch) -> (loss, info)`` computes the loss of :mod:`trainer.losses` on a batch from
:class:`trainer.dataset.FrameWindowDataset`; ``predict(images, motion)`` gives the raw heads.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace

import torch
import torch.nn.functional as F
from torch import nn

from sim.vocab import MOTION_FIELDS, N_TARGETS, VIEWS

N_VIEWS = len(VIEWS)
MOTION_DIM = len(MOTION_FIELDS)
"""Fields per stored motion state (``sim.vocab.MOTION_FIELDS``)."""
MOTION_INPUTS = {"pose": (0, 7), "full": (0, 1, 3, 7, 8, 9, 10, 11)}
TARGET_SCALE = 20.0
"""Target points are divided by this [m] so they are O(1)."""
VIEW_POOLS = ("grid", "mean")
BACKBONE_HELP = "tiny (default: a 5-layer CNN), resnet18, or timm:<name> (needs the [timm] extra)"
GRID_HW = (3, 4)
GRID_C = 32
"""Channels per grid cell after the 1x1 reduction."""
"""The spatial grid each view's feature map is pooled to for ``view_pool='grid'``."""
MAX_WINDOW = 64
"""Longest history a config may ask for (the paper uses 4)."""
MAX_IMAGE_SIDE = 512
MAX_PARAMS = 200_000_000
"""Largest model a checkpoint may describe (0.8 GB of fp32 weights); checked before building."""
"""``motion_inputs`` -> indices into the stored motion state (see the module docstring)."""


@dataclass(frozen=True)
class MobcConfig:
    """MOBC hyper-parameters (validated; stored in every checkpoint manifest)."""

    backbone: str = "tiny"
    """'tiny' | 'resnet18' | 'timm:<name>'."""
    image_hw: tuple[int, int] = (72, 128)
    window: int = 4
    """Frames of history per sample (the temporal embedding's length)."""
    motion_inputs: str = "pose"
    """Motion fields the model reads: 'pose' or 'full' (module docstring)."""
    d_model: int = 128
    layers: int = 4
    heads: int = 4
    dropout: float = 0.1
    view_pool: str = "grid"
    """How a view's feature map becomes its token: 'grid' keeps a 3 x 4 grid of cells (module
    docstring), 'mean' averages it to one vector (the spatial layout is lost)."""
    route_targets: bool = True
    """Read the route target points (one route token per sample)."""
    no_state_encoder: bool = False
    no_transformer: bool = False
    pretrained: bool = False
    """timm backbones only: load pretrained weights (needs them available locally)."""
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        # A config also arrives from checkpoint manifests, which are files from elsewhere:
        # check types and ranges before anything is built (a window of 10**9 or a d_model of
        # -4 must be a clear refusal, not a traceback or a huge allocation).
        def need(ok: bool, what: str) -> None:
            if not ok:
                raise ValueError(f"MOBC config: {what}")

        def is_int(v: object) -> bool:
            return isinstance(v, int) and not isinstance(v, bool)

        need(isinstance(self.backbone, str), f"backbone must be a string, got {self.backbone!r}")
        if not (self.backbone in ("tiny", "resnet18") or self.backbone.startswith("timm:")):
            raise ValueError(
                f"unknown backbone {self.backbone!r}; use tiny, resnet18 or timm:<name>"
            )
        hw = self.image_hw
        need(
            isinstance(hw, list | tuple) and len(hw) == 2 and all(is_int(v) for v in hw),
            f"image_hw must be two integers [height, width], got {hw!r}",
        )
        need(
            all(16 <= v <= MAX_IMAGE_SIDE for v in hw), f"image_hw must be in 16..{MAX_IMAGE_SIDE}"
        )
        object.__setattr__(self, "image_hw", (int(hw[0]), int(hw[1])))
        for name, lo, hi in (
            ("window", 1, MAX_WINDOW),
            ("d_model", 8, 2048),
            ("layers", 1, 32),
            ("heads", 1, 64),
        ):
            v = getattr(self, name)
            need(is_int(v) and lo <= v <= hi, f"{name} must be an integer in {lo}..{hi}, got {v!r}")
        need(self.d_model % self.heads == 0, "d_model must be divisible by heads")
        need(
            isinstance(self.dropout, int | float)
            and not isinstance(self.dropout, bool)
            and 0.0 <= self.dropout < 1.0,
            f"dropout must be a number in [0, 1), got {self.dropout!r}",
        )
        need(self.view_pool in VIEW_POOLS, f"view_pool must be one of {', '.join(VIEW_POOLS)}")
        for name in ("no_state_encoder", "no_transformer", "pretrained", "route_targets"):
            need(isinstance(getattr(self, name), bool), f"{name} must be true or false")
        if self.motion_inputs not in MOTION_INPUTS:
            raise ValueError(f"motion_inputs must be one of {', '.join(MOTION_INPUTS)}")
        need(isinstance(self.extra, dict), "extra must be a mapping")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> MobcConfig:
        if not isinstance(d, dict):
            raise ValueError(f"MOBC config must be a mapping, got {type(d).__name__}")
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"MOBC config: unknown fields {sorted(unknown)}")
        return cls(**d)

    def parameter_count(self) -> int:
        """Parameters of the model this config builds, counted on the meta device (nothing is
        allocated), so a manifest cannot make the loader allocate a huge model."""
        with torch.device("meta"):
            m = Mobc(replace(self, pretrained=False))
        return sum(p.numel() for p in m.parameters())


def _conv(cin: int, cout: int, k: int, s: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, s, k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)
    )


class TinyBackbone(nn.Module):
    """Strided CNN: 72x128 -> 5 stride-2 stages -> a 128-channel 3 x 4 feature map."""

    out_dim = 128

    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(
            _conv(3, 16, 5, 2),
            _conv(16, 32, 3, 2),
            _conv(32, 64, 3, 2),
            _conv(64, 96, 3, 2),
            _conv(96, 128, 3, 2),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class _Basic(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.c1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.b1 = nn.BatchNorm2d(cout)
        self.c2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.b2 = nn.BatchNorm2d(cout)
        self.down = (
            nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
            if stride != 1 or cin != cout
            else nn.Identity()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.b1(self.c1(x)))
        return F.relu(self.b2(self.c2(y)) + self.down(x))


class ResNet18(nn.Module):
    """ResNet-18 (He et al. 2016) without pooling and classifier: a 512-channel feature map."""

    out_dim = 512

    def __init__(self) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(3, 64, 7, 2, 3, bias=False),
            nn.BatchNorm2d(64),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        )
        chans = [64, 128, 256, 512]
        layers, cin = [], 64
        for i, c in enumerate(chans):
            layers += [_Basic(cin, c, 1 if i == 0 else 2), _Basic(c, c, 1)]
            cin = c
        self.layers = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(self.stem(x))


def make_backbone(cfg: MobcConfig) -> nn.Module:
    if cfg.backbone == "tiny":
        return TinyBackbone()
    if cfg.backbone == "resnet18":
        return ResNet18()
    name = cfg.backbone.split(":", 1)[1]
    try:
        import timm  # noqa: PLC0415  (optional extra)
    except ImportError:
        raise ValueError(
            f"backbone {cfg.backbone!r} needs timm: pip install 'hilobc-lab[timm]'"
        ) from None
    m = timm.create_model(name, pretrained=cfg.pretrained, num_classes=0)
    return _TimmMap(m)


class _TimmMap(nn.Module):
    """A timm model's ``forward_features`` as a feature map (B, C, h, w)."""

    def __init__(self, m: nn.Module) -> None:
        super().__init__()
        self.m = m
        self.out_dim = m.num_features  # type: ignore[attr-defined]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self.m.forward_features(x)  # type: ignore[operator]
        if f.ndim == 3:  # a vision transformer's tokens: no grid, one averaged cell
            f = f.mean(dim=1)[:, :, None, None]
        elif f.shape[1] != self.out_dim:  # channels-last maps (some timm families)
            f = f.permute(0, 3, 1, 2)
        return f


class MotionEncoder(nn.Module):
    """1-D CNN over the motion history: (B, T, n_in) -> (B, T, 64)."""

    out_dim = 64

    def __init__(self, n_in: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv1d(n_in, 32, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv1d(32, 64, 3, padding=1),
            nn.ReLU(inplace=True),
        )

    def forward(self, m: torch.Tensor) -> torch.Tensor:
        return self.net(m.transpose(1, 2)).transpose(1, 2)


# Motion normalisation: rough scales of each field (speed, accel, s, lateral, x, y, heading,
# heading_error, yaw_rate, steer, throttle, brake), so the inputs are O(1).
MOTION_SCALE = torch.tensor([20.0, 4.0, 1000.0, 2.0, 1000.0, 1000.0, 3.14, 0.5, 0.5, 1.0, 1.0, 1.0])


class Mobc(nn.Module):
    """The MOBC network (see module docstring)."""

    def __init__(self, cfg: MobcConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or MobcConfig()
        self.motion_idx = list(MOTION_INPUTS[cfg.motion_inputs])
        d = cfg.d_model
        if cfg.no_state_encoder:
            self.vis_proj = nn.Linear(3 * 9 * 16, d)
            self.mot_proj = nn.Linear(len(self.motion_idx), d)
        else:
            self.backbone = make_backbone(cfg)
            c = self.backbone.out_dim
            if cfg.view_pool == "grid":
                # 1x1 reduction, then every cell of the 3 x 4 grid keeps its own weights in the
                # projection: where a lane marking or a car is in the view survives.
                self.grid_reduce = nn.Sequential(nn.Conv2d(c, GRID_C, 1), nn.ReLU(inplace=True))  # type: ignore[arg-type]
                self.vis_proj = nn.Linear(GRID_C * GRID_HW[0] * GRID_HW[1], d)
            else:
                self.vis_proj = nn.Linear(c, d)  # type: ignore[arg-type]
            self.motion = MotionEncoder(len(self.motion_idx))
            self.mot_proj = nn.Linear(MotionEncoder.out_dim, d)
        self.pose = nn.Parameter(torch.zeros(N_VIEWS, d))
        self.temporal = nn.Parameter(torch.zeros(cfg.window, d))
        self.action_token = nn.Parameter(torch.zeros(1, 1, d))
        nn.init.normal_(self.pose, std=0.02)
        nn.init.normal_(self.temporal, std=0.02)
        nn.init.normal_(self.action_token, std=0.02)
        if cfg.route_targets:
            self.route_proj = nn.Sequential(nn.Linear(2 * N_TARGETS, d), nn.GELU(), nn.Linear(d, d))
            self.route_embed = nn.Parameter(torch.zeros(1, 1, d))
            nn.init.normal_(self.route_embed, std=0.02)
        n_tok = N_VIEWS * cfg.window + 1 + int(cfg.route_targets)
        if cfg.no_transformer:
            self.mlp = nn.Sequential(
                nn.Linear(n_tok * d, 2 * d),
                nn.GELU(),
                nn.Linear(2 * d, d),
                nn.GELU(),
                nn.Linear(d, d),
            )
        else:
            layer = nn.TransformerEncoderLayer(
                d,
                cfg.heads,
                4 * d,
                cfg.dropout,
                activation="gelu",
                batch_first=True,
                norm_first=True,
            )
            self.encoder = nn.TransformerEncoder(layer, cfg.layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)
        self.head_act = nn.Linear(d, 3)
        self.head_brake = nn.Linear(d, 1)
        self.head_to = nn.Linear(d, 1)
        self.register_buffer("motion_scale", MOTION_SCALE.clone(), persistent=False)
        self.posterior_std: dict[str, torch.Tensor] | None = None
        """The Bayesian round's posterior spread of the adapted weights (``trainer.bayes``),
        or None: then the policy reports no uncertainty."""
        self.head_covariance: torch.Tensor | None = None
        """The action head's full posterior covariance, (3, d+1, d+1) (``trainer.bayes.
        head_laplace``), or None: the uncertainty then uses the mean-field spreads."""

    # -- encoders --------------------------------------------------------------------------

    def encode_views(self, images: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) uint8 RGB, or float in [0, 1] -> (N, d_model) view features."""
        h, w = self.cfg.image_hw
        if images.dtype == torch.uint8:
            images = images.float() / 255.0
        if self.cfg.no_state_encoder:
            x = F.adaptive_avg_pool2d(images, (9, 16)).flatten(1)
            return self.vis_proj(x)
        if tuple(images.shape[-2:]) == (2 * h, 2 * w):
            images = F.avg_pool2d(images, 2)  # the default 144x256 -> 72x128: cheap, alias-free
        elif tuple(images.shape[-2:]) != (h, w):
            images = F.interpolate(
                images, size=(h, w), mode="bilinear", align_corners=False, antialias=True
            )
        f = self.backbone((images - 0.45) / 0.25)
        if self.cfg.view_pool == "grid":
            f = self.grid_reduce(F.adaptive_avg_pool2d(f, GRID_HW)).flatten(1)
        else:
            f = f.mean(dim=(2, 3))
        return self.vis_proj(f)

    def encode_motion(self, motion: torch.Tensor) -> torch.Tensor:
        """(B, T, 12) -> (B, T, d_model)."""
        m = (motion / self.motion_scale)[..., self.motion_idx]
        if self.cfg.no_state_encoder:
            return self.mot_proj(m)
        return self.mot_proj(self.motion(m))

    def fuse(
        self,
        view_feats: torch.Tensor,
        motion_feats: torch.Tensor,
        targets: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B, T, 3, d), (B, T, d) and the targets (B, 2 * N_TARGETS) [m] -> the action token's
        output (B, d)."""
        return self.tail(self.body(view_feats, motion_feats, targets))

    def body(
        self,
        view_feats: torch.Tensor,
        motion_feats: torch.Tensor,
        targets: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Everything up to the last Transformer layer: the tokens (B, n, d) it reads (with no
        Transformer, the flattened token sequence (B, n * d) the MLP reads). The Bayesian
        update (``trainer.bayes``) adapts :meth:`tail` and the heads on these, frozen."""
        B, T = view_feats.shape[:2]
        tok = (
            view_feats
            + motion_feats[:, :, None, :]
            + self.pose[None, None]
            + self.temporal[None, :T, None]
        )
        tok = tok.reshape(B, T * N_VIEWS, -1)
        parts = [self.action_token.expand(B, -1, -1), tok]
        if self.cfg.route_targets:
            if targets is None:
                raise ValueError("this MOBC reads the route target points: pass targets")
            r = self.route_proj(targets.to(tok.dtype) / TARGET_SCALE)[:, None] + self.route_embed
            parts.insert(1, r)
        tok = torch.cat(parts, dim=1)
        if self.cfg.no_transformer:
            if self.cfg.window > T:
                pad = torch.zeros(
                    B,
                    (self.cfg.window - T) * N_VIEWS,
                    tok.shape[-1],
                    dtype=tok.dtype,
                    device=tok.device,
                )
                tok = torch.cat([tok, pad], dim=1)
            return self.mlp[:-1](tok.flatten(1))
        for layer in self.encoder.layers[:-1]:
            tok = layer(tok)
        return tok

    def tail(self, tok: torch.Tensor) -> torch.Tensor:
        """:meth:`body`'s output -> the action token's output (B, d): the last Transformer
        layer (or the MLP's last linear layer) and the final norm."""
        if self.cfg.no_transformer:
            return self.norm(self.mlp[-1](tok))
        # Only the action token's output is read: the last layer is computed for that one
        # query (the same maths as the full pre-norm layer's token 0, about 10x cheaper).
        layer = self.encoder.layers[-1]
        h = layer.norm1(tok)
        a = layer.self_attn(h[:, :1], h, h, need_weights=False)[0]
        x = tok[:, :1] + layer.dropout1(a)
        x = x + layer._ff_block(layer.norm2(x))
        return self.norm(x[:, 0])

    def heads(self, z: torch.Tensor) -> dict[str, torch.Tensor]:
        a = self.head_act(z)
        return {
            "steer": torch.tanh(a[:, 0]),
            "throttle": torch.sigmoid(a[:, 1]),
            "brake": torch.sigmoid(a[:, 2]),
            "brake_logit": self.head_brake(z)[:, 0],
            "to_logit": self.head_to(z)[:, 0],
        }

    def predict(
        self, images: torch.Tensor, motion: torch.Tensor, targets: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """images (B, T, 3, 3, H, W) uint8 or float in [0, 1]; motion (B, T, 12); targets
        (B, 2 * N_TARGETS) [m] of the newest frame -> the heads."""
        B, T = images.shape[:2]
        v = self.encode_views(images.reshape(B * T * N_VIEWS, *images.shape[-3:])).reshape(
            B, T, N_VIEWS, -1
        )
        return self.heads(self.fuse(v, self.encode_motion(motion), targets))

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        from trainer.losses import mobc_loss

        out = self.predict(batch["images"], batch["motion"], batch.get("targets"))
        loss, parts = mobc_loss(out, batch)
        return loss, {k: float(v) for k, v in parts.items()}


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
