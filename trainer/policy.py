"""MobcPolicy: MOBC as a driving policy for the episode runner and the live loop.

``act(observation) -> (action, p_to, uncertainty)``. It keeps its own history of the last
``window`` frames: the view features of past frames are cached, so each step runs the visual
backbone only on the newest three views. ``reset()`` clears the history. The uncertainty is the
epistemic one of a Bayesian round's posterior (``trainer.bayes.head_uncertainty``: the action
head's posterior in closed form, cheap enough for the live loop; ``mc_samples`` > 0 draws the
whole adapted posterior instead, ``trainer.bayes.mc_uncertainty``, about 1.7 ms per draw); None
for a model without a posterior.

**P_to calibration**: a round calibrates the takeover head on held-out deployment episodes
(``trainer.calibration``: Platt scaling, ``p = sigmoid(a * logit + b)``), stores ``(a, b)`` in
the manifest, and the policy applies it, so every consumer (the arbitration, the robot gate,
the recorded P_to, the dashboard) sees the calibrated probability. **Fusion**: the manifest's
``fusion`` setting (``sim.hil.fusion.FusionConfig``) is the arbitration the model was chosen
with; the episode runner uses it unless told otherwise.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch

from sim.hil.fusion import FusionConfig
from storage.images import DEFAULT_QUALITY
from trainer.model import N_VIEWS, Mobc
from trainer.processor import ViewProcessor, to_action


class MobcPolicy:
    """Torch's thread count is the caller's to set (process-wide): the CLI sets 1 thread for
    in-process drives, rollout workers get ``OMP_NUM_THREADS=1`` (``sim/jobs.py``)."""

    def __init__(
        self,
        model: Mobc,
        mc_samples: int = 0,
        seed: int = 0,
        calibration: tuple[float, float] = (1.0, 0.0),
        fusion: FusionConfig | None = None,
        jpeg_quality: int = DEFAULT_QUALITY,
    ) -> None:
        self.model = model.eval()
        self.processor = ViewProcessor(model.cfg.image_hw, jpeg_quality)
        """The dataset's own view processing (``trainer.processor``): no train/serve skew."""
        self.mc_samples = mc_samples
        self.calibration = (float(calibration[0]), float(calibration[1]))
        """Platt scaling ``(a, b)`` of the takeover logit (identity: (1, 0))."""
        self.fusion = fusion
        """The model's own arbitration setting (None: the runner's default, eq. 4)."""
        self._gen = torch.Generator().manual_seed(seed)  # reproducible drives
        self.reset()

    def reset(self) -> None:
        self._views: deque[torch.Tensor] = deque(maxlen=self.model.cfg.window)
        self._motion: deque[np.ndarray] = deque(maxlen=self.model.cfg.window)

    def act_arrays(
        self,
        views: tuple[np.ndarray, np.ndarray, np.ndarray],
        motion: np.ndarray,
        targets: np.ndarray | tuple[float, ...] | None = None,
    ):
        """One step from three (H, W, 3) uint8 BGR views, a 12-d motion state and the route
        target points (``2 * N_TARGETS`` numbers [m], the plan's)."""
        # The render goes through the stored JPEG encoding and the dataset's decode, so the
        # model sees what it was trained on; the decode also downscales in uint8, before any
        # float work.
        return self.act_input(self.processor.from_render(views), motion, targets)

    @torch.inference_mode()
    def act_input(
        self,
        rgb: np.ndarray,
        motion: np.ndarray,
        targets: np.ndarray | tuple[float, ...] | None = None,
    ):
        """One step from model input as the processor makes it: (3, h, w, 3) uint8 RGB at the
        model's ``image_hw`` (``trainer.processor.ViewProcessor``)."""
        from sim.world.control import Action

        imgs = torch.from_numpy(np.ascontiguousarray(rgb.transpose(0, 3, 1, 2)))
        feats = self.model.encode_views(imgs)  # (3, d) from uint8
        self._views.append(feats)
        self._motion.append(np.asarray(motion, np.float32))
        while len(self._views) < self.model.cfg.window:  # pad the start with the first frame
            self._views.appendleft(self._views[0])
            self._motion.appendleft(self._motion[0])
        v = torch.stack(list(self._views))[None]  # (1, T, 3, d)
        m = torch.from_numpy(np.stack(self._motion))[None]
        tg = None
        if targets is not None and len(targets):
            tg = torch.as_tensor(np.asarray(targets, np.float32))[None]
        tok = self.model.body(
            v.reshape(1, -1, N_VIEWS, v.shape[-1]), self.model.encode_motion(m), tg
        )
        z = self.model.tail(tok)
        out = self.model.heads(z)
        unc = None
        post = getattr(self.model, "posterior_std", None)
        if post:
            from trainer.bayes import head_uncertainty, mc_uncertainty

            if self.mc_samples:
                unc = float(mc_uncertainty(self.model, post, tok, self.mc_samples, self._gen)[0])
            else:
                cov = getattr(self.model, "head_covariance", None)
                unc = float(head_uncertainty(self.model, post, z, cov)[0])
        a = Action.clipped(*to_action(
            float(out["steer"][0]), float(out["throttle"][0]), float(out["brake"][0]),
            float(torch.sigmoid(out["brake_logit"])[0]),
        ))  # fmt: skip
        ca, cb = self.calibration
        p_to = float(torch.sigmoid(ca * out["to_logit"][0].float() + cb))
        return a, p_to, unc

    def act(self, observation):
        if observation.cameras is None:
            raise ValueError("MobcPolicy needs camera views: observe(world, cameras=True)")
        return self.act_arrays(
            observation.cameras.views(), observation.motion.as_vector(), observation.plan.targets
        )
