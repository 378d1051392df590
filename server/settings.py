"""Settings of the live server: pydantic-settings, read from ``HILOBC_*`` environment variables
and an optional env file (``HILOBC_ENV_FILE``), loaded in :func:`server.app.create_app`, never
at import time. ``hilobc serve`` options override them."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="HILOBC_", extra="forbid")

    db_url: str = "sqlite:///data/hilobc.db"
    host: str = "127.0.0.1"
    """Bind address of the API, which also serves the dashboard at ``/dashboard/`` (loopback
    unless configured)."""
    port: int = Field(8000, ge=0, le=65535)
    """REST API port (0: a free one, for tests)."""
    viser_port: int = Field(0, ge=0, le=65535)
    """viser's own port, on loopback only and never to be published: browsers reach the
    dashboard through the API (``/dashboard/``), and viser refuses any other connection
    (``webui.gate``). 0: a free one."""
    ui: bool = True
    """Start the viser dashboard."""
    rate_hz: float = Field(15.0, ge=1.0, le=60.0)
    routes: list[str] = ["tiny-00", "short-00", "long-00"]
    """The route playlist (ids of ``hilobc routes``)."""
    agent: str = "weak"
    """The base agent."""
    model: str | None = "active"
    """MOBC beside the base agent: 'active' (follow the registry: promotions and roll backs
    swap in), a version id, a checkpoint path, a shipped name ('pi0'), or None for the base
    agent alone. With 'active' and an empty registry the shipped pi_0 is registered first."""
    episode_frames: int | None = Field(None, ge=1)
    """End each episode after this many frames (short demos and tests; None: the route)."""
    seed: int = Field(0, ge=0)
    threshold: float = Field(0.6, gt=0.0)
    """Takeover alert threshold on T."""
    gate_p_to: float | None = Field(None, gt=0.0, lt=1.0)
    """Robot gate: MOBC's P_to above this also raises the takeover alert (None: off)."""
    gate_uncertainty: float | None = Field(None, gt=0.0)
    """Robot gate: MOBC's epistemic uncertainty above this also raises the alert (None: off;
    needs a model with a posterior, ``--mode bayes``)."""
    deadman_s: float = Field(0.5, ge=0.05, le=10.0)
    supervisor_name: str = "supervisor"
    """Who supervises (stored on episodes as ``human:<name>``)."""
    station: str = Field("station-1", pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
    """This server's supervisor station, stored on every episode it records: several stations
    share one database (README, "Lab deployment")."""
    api_token: SecretStr | None = None
    """When set, mutating routes need ``Authorization: Bearer``, and the dashboard and the
    WebSockets need it or the session cookie of the dashboard's login form."""
    cors_origins: list[str] = []
    """CORS is off unless origins are listed."""
    allowed_hosts: list[str] = []
    """Host names the API answers besides loopback (127.0.0.1, localhost, ::1) and ``host``:
    any other ``Host`` header gets 400, so a rebound DNS name cannot reach the car. List the
    name or address remote supervisors use when binding beyond loopback."""
    retention_hours: float | None = Field(None, ge=0.0, allow_inf_nan=False)
    """Clear the camera views no training set needs from episodes that ended longer ago than
    this [h] (``storage.retention``; interventions and their context are always kept). None:
    keep every view."""
    retention_interval_s: float = Field(3600.0, ge=1.0, allow_inf_nan=False)
    """How often the server applies ``retention_hours`` [s]."""
    read_timeout_s: float = Field(10.0, gt=0.0, le=3600.0, allow_inf_nan=False)
    """A request's headers and body must arrive within this [s] (``server.protocol``), or
    the connection is closed."""
    max_body_bytes: int = Field(64 * 1024, ge=1024)
    trainer_mode: Literal["inprocess", "external", "off"] = "inprocess"
    """``inprocess``: a low-priority child process trains; ``external``: ``hilobc trainer``
    claims queued rounds; ``off``: rounds stay queued."""
    trainer_threads: int = Field(1, ge=1, le=64)
    round_scale: Literal["ci", "smoke", "full"] = "smoke"
    """Training and validation sizes of a round (``workflow.scales.SCALES``)."""
    round_mode: Literal["finetune", "full", "bayes"] = "finetune"
    """How live rounds update the served model (``hilobc train --mode``); 'finetune' until
    bayes is measured to be no worse (README)."""
    capacity: int | None = Field(None, ge=1)
    """Capacity trigger: intervention frames that start a round (default: the scale's)."""
    auto_rounds: bool = True
    """Start rounds from the capacity and bottleneck triggers (requests always work)."""
    margin: float = Field(1.0, ge=0.0, le=100.0)
    """DS points by which a candidate must beat pi_opt on validation to be promoted."""
    round_se_factor: float = Field(2.0, ge=0.0, le=10.0)
    """Promotion: the mean paired validation dDS must exceed this many standard errors."""
    round_is_tolerance: float = Field(0.01, ge=0.0, le=1.0)
    """Promotion: the largest drop of validation IS allowed."""
    round_freeze_trunk: bool = False
    """Rounds train the last layer and the heads on cached tokens (``hilobc rounds
    --freeze-trunk``)."""
    round_calibration_folds: int = Field(0, ge=0, le=10)
    """With ``round_freeze_trunk``: P_to calibrated on out-of-fold logits of this many folds of
    the training episodes (``hilobc rounds --calibration-folds``; 0: the held-out half)."""
    round_lr: float | None = Field(None, gt=0.0, le=1.0)
    """A round's learning rate (None: the fine-tuning default)."""
    round_epochs: int | None = Field(None, ge=1, le=1000)
    """A round's epochs (None: the scale's)."""
    round_validation_workers: int | None = Field(None, ge=1, le=16)
    """Validation routes a live round drives at a time (None: two where the trainer's machine
    has 2 cores or more, else one: ``workflow.rounds.live_validation_workers``)."""
    round_prevalidate: bool = True
    """Validate the served model on the rounds' validation routes while the supervisor drives
    (in the trainer, once per model), so a requested round validates only its candidate."""
    round_fusion: Literal["blend", "gate"] | None = None
    """The arbitration a round's candidate is validated with and ships in its manifest (which
    the live loop then drives it with); None: eq. 4 (``blend``)."""
    round_tau_on: float = Field(0.5, gt=0.0, lt=1.0)
    round_tau_off: float = Field(0.3, ge=0.0, lt=1.0)
    round_tau_share: float | None = Field(None, gt=0.0, lt=1.0)
    """Gate: each candidate's thresholds are chosen on held-out frames so that at most this
    share of ordinary frames pass ``tau_on`` (``sim.hil.fusion``); None: as given."""
    round_agree_steer: float | None = Field(None, gt=0.0, le=2.0)
    """Gate: MOBC hands back only when the base steers within this of it, or after
    ``round_max_hold_s`` (``sim.hil.fusion``); None: P_to alone decides."""
    round_max_hold_s: float = Field(5.0, ge=0.0, le=60.0)
    round_side_yield: float | None = Field(None, ge=0.0, le=2.0)
    """The base steers while its perception has a car beside the ego on the side MOBC would
    steer toward by more than this (``sim.hil.fusion``); None: off."""
    round_steer_only: bool = False
    round_brake_safe: bool = False
    models_dir: str = "data/models"
    jpeg_quality: int = Field(85, ge=10, le=100)

    @field_validator("routes")
    @classmethod
    def _routes(cls, v: list[str]) -> list[str]:
        if not v:
            raise ValueError("the playlist needs at least one route")
        return v

    @field_validator("model")
    @classmethod
    def _model(cls, v: str | None) -> str | None:
        if v is not None and v.strip().lower() in ("", "none", "off"):
            return None
        return v

    @model_validator(mode="after")
    def _check(self) -> Settings:
        if self.port and self.port == self.viser_port:
            raise ValueError("the API and the dashboard need different ports")
        self.round_fusion_json()  # a bad combination (tau_off > tau_on, ...) fails at start
        if self.round_calibration_folds:  # folds need a frozen trunk (checked by the trainer)
            from trainer.train import TrainConfig

            TrainConfig(**self.round_train_options())
        return self

    def round_fusion_json(self) -> dict | None:
        """The rounds' fusion (``sim.hil.fusion.FusionConfig`` as JSON), or None for eq. 4."""
        if self.round_fusion is None:
            if (
                self.round_steer_only
                or self.round_brake_safe
                or self.round_tau_share
                or self.round_agree_steer
                or self.round_side_yield is not None
            ):
                raise ValueError(
                    "round_steer_only, round_brake_safe, round_tau_share, round_agree_steer "
                    "and round_side_yield need round_fusion"
                )
            return None
        from sim.hil.fusion import FusionConfig

        kw: dict = {"mode": self.round_fusion, "brake_safe": self.round_brake_safe,
                    "steer_only": self.round_steer_only}  # fmt: skip
        if self.round_fusion == "gate":
            kw |= {"tau_on": self.round_tau_on, "tau_off": self.round_tau_off}
        if self.round_tau_share is not None:
            kw["tau_share"] = self.round_tau_share  # FusionConfig refuses it beside blend
        if self.round_agree_steer is not None:
            kw |= {"agree_steer": self.round_agree_steer, "max_hold_s": self.round_max_hold_s}
        if self.round_side_yield is not None:
            kw["side_yield"] = self.round_side_yield
        return FusionConfig(**kw).to_json()

    def round_train_options(self) -> dict:
        """``hilobc train`` options of the rounds (``workflow.training.run_training``)."""
        opts: dict = {"freeze_trunk": self.round_freeze_trunk}
        if self.round_lr is not None:
            opts["lr"] = self.round_lr
        if self.round_epochs is not None:
            opts["epochs"] = self.round_epochs
        if self.round_calibration_folds:
            opts["calibration_folds"] = self.round_calibration_folds
        return opts
