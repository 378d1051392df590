"""Checkpoints: weights in safetensors plus a JSON manifest; atomic and durable writes;
verified loads. Never unpickles anything.

Layout: ``<name>.safetensors`` and ``<name>.json`` side by side. The manifest holds the model
config, the sha256 of the weights file, the parent version, the dataset snapshot and the
metrics. A Bayesian round's checkpoint adds ``<name>.posterior.safetensors``: the posterior
standard deviation of each adapted weight and the action head's covariance (``trainer.bayes``,
key ``head_act:covariance``); the manifest's ``posterior`` names the file, its sha256 and its
tensors, and a load verifies all of it (the covariance: shape, float32, symmetric, positive
definite) and attaches them as ``model.posterior_std`` and ``model.head_covariance``.

Writes: temp file in the same directory, fsync, ``os.replace``, then fsync the directory (so
the rename itself survives power loss). Loads verify the sha256, the tensor names and shapes
against a model built from the manifest's config, and that every tensor is finite; any failure
raises :class:`CheckpointError` with the reason.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from dataclasses import replace
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load, save

from storage.files import fsync_path
from trainer.bayes import HEAD_COVARIANCE
from trainer.model import MAX_PARAMS, Mobc, MobcConfig


class CheckpointError(ValueError):
    """A checkpoint that is missing, corrupted, truncated, non-finite or does not fit."""


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        os.fchmod(fd, 0o644)  # mkstemp makes 0600; checkpoints are shared with the lab
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        fsync_path(path.parent)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _strict_json(obj: object) -> str:
    """JSON without NaN/Infinity (not JSON): non-finite metrics are written as null."""

    def clean(v: object) -> object:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [clean(x) for x in v]
        return v

    return json.dumps(clean(obj), indent=2, sort_keys=True, allow_nan=False)


def save_checkpoint(
    model: Mobc,
    path: str | Path,
    parent: int | str | None = None,
    dataset: dict | None = None,
    metrics: dict | None = None,
    posterior_std: dict[str, torch.Tensor] | None = None,
    head_covariance: torch.Tensor | None = None,
    settings: dict | None = None,
) -> dict:
    """Write ``path`` (.safetensors) and its manifest (.json), and the posterior spreads when
        given (a Bayesian round; with the action head's covariance, ``trainer.bayes.head_laplace``,
        in the same file); ``settings`` (``calibration``, ``fusion``) go into the manifest as they are;
    returns the manifest."""
    path = Path(path).with_suffix(".safetensors")
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    bad = [k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        # A diverged round must not become a model version that cannot be loaded.
        raise CheckpointError(f"refusing to save non-finite weights ({', '.join(bad[:3])})")
    blob = save(state)
    sha = hashlib.sha256(blob).hexdigest()
    manifest = {
        "format": "hilobc-mobc/1",
        "weights": path.name,
        "sha256": sha,
        "config": model.cfg.to_dict(),
        "parent": parent,
        "dataset": dataset or {},
        "metrics": metrics or {},
        # How the model is served: P_to's calibration (trainer.calibration) and the fusion
        # (sim.hil.fusion) it was chosen with; read by trainer.agent.load_policy.
        **(settings or {}),
    }
    if posterior_std is not None:
        post = {k: v.detach().cpu().float().contiguous() for k, v in posterior_std.items()}
        params = dict(model.named_parameters())
        bad = [k for k, v in post.items()
               if k not in params or v.shape != params[k].shape or not bool((v > 0).all())
               or not torch.isfinite(v).all()]  # fmt: skip
        if bad:
            raise CheckpointError(f"refusing to save an invalid posterior ({', '.join(bad[:3])})")
        if head_covariance is not None:
            cov = head_covariance.detach().cpu().float().contiguous()
            if _covariance_problem(cov, model) is not None:
                raise CheckpointError(f"refusing to save: {_covariance_problem(cov, model)}")
            post[HEAD_COVARIANCE] = cov
        pblob = save(post)
        ppath = path.with_name(path.stem + ".posterior.safetensors")
        manifest["posterior"] = {"file": ppath.name, "sha256": hashlib.sha256(pblob).hexdigest(),
                                 "params": sorted(post)}  # fmt: skip
        _atomic_write(ppath, pblob)
    _atomic_write(path, blob)
    _atomic_write(path.with_suffix(".json"), _strict_json(manifest).encode())
    return manifest


def _covariance_problem(cov: torch.Tensor, model: Mobc) -> str | None:
    """Why ``cov`` is not a valid action-head covariance for ``model`` (None if it is)."""
    n_out, n_in = model.head_act.weight.shape
    if tuple(cov.shape) != (n_out, n_in + 1, n_in + 1):
        return (
            f"the head covariance has shape {tuple(cov.shape)}, not {(n_out, n_in + 1, n_in + 1)}"
        )
    if cov.dtype != torch.float32:
        return f"the head covariance is {cov.dtype}, not float32"
    if not torch.isfinite(cov).all() or not torch.allclose(cov, cov.transpose(1, 2), atol=1e-6):
        return "the head covariance is not a finite symmetric matrix"
    # Positive definite (a symmetric matrix with a positive diagonal can still give negative
    # variances: the uncertainty would read 0 and an uncertainty gate never fire).
    eig = torch.linalg.eigvalsh(cov.double())
    if not bool((eig > 1e-6 * eig.amax(dim=1, keepdim=True).clamp_min(1e-30)).all()):
        return "the head covariance is not positive definite"
    return None


def _load_posterior(path: Path, manifest: dict, model: Mobc) -> dict[str, torch.Tensor] | None:
    spec = manifest.get("posterior")
    if spec is None:
        return None
    if not isinstance(spec, dict) or not isinstance(spec.get("file"), str):
        raise CheckpointError(f"manifest of {path}: 'posterior' is not a valid entry")
    ppath = path.with_name(Path(spec["file"]).name)  # beside the weights, never elsewhere
    if not ppath.is_file():
        raise CheckpointError(f"checkpoint {path}: its posterior {ppath.name} is missing")
    blob = ppath.read_bytes()
    if hashlib.sha256(blob).hexdigest() != spec.get("sha256"):
        raise CheckpointError(f"checkpoint {path}: posterior {ppath.name} is corrupted")
    try:
        post = load(blob)
    except (SafetensorError, OSError) as e:
        raise CheckpointError(f"posterior {ppath} is not a valid safetensors file: {e}") from None
    params = dict(model.named_parameters())
    cov = post.pop(HEAD_COVARIANCE, None)
    if cov is not None and (why := _covariance_problem(cov, model)) is not None:
        raise CheckpointError(f"posterior {ppath}: {why}")
    model.head_covariance = cov  # type: ignore[assignment]
    for k, v in post.items():
        if k not in params or v.shape != params[k].shape:
            raise CheckpointError(f"posterior {ppath}: tensor {k} does not fit the model")
        if not torch.isfinite(v).all() or not bool((v > 0).all()):
            raise CheckpointError(f"posterior {ppath}: tensor {k} is not a positive spread")
    return post


def load_checkpoint(path: str | Path, expected_sha256: str | None = None) -> tuple[Mobc, dict]:
    """Load and verify a checkpoint; returns the model (eval mode) and its manifest.

    Checked, in order, before anything is built: the manifest's config (types, ranges, and the
    parameter count on the meta device, :data:`trainer.model.MAX_PARAMS`); the file's sha256
    against the manifest and, when given, against ``expected_sha256`` (the registry's record:
    the manifest sits beside the file it vouches for and can be rewritten with it); then every
    tensor's name, shape, dtype and finiteness against the model the config builds. A
    manifest's ``pretrained`` flag is ignored: the weights are the checkpoint's."""
    path = Path(path).with_suffix(".safetensors")
    man_path = path.with_suffix(".json")
    if not path.is_file() or not man_path.is_file():
        raise CheckpointError(f"checkpoint {path} or its manifest {man_path.name} is missing")
    try:
        manifest = json.loads(man_path.read_text())
        if not isinstance(manifest, dict):
            raise ValueError("the manifest is not a JSON object")
        cfg = replace(MobcConfig.from_dict(manifest["config"]), pretrained=False)
    except (ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"manifest {man_path} is unreadable or invalid: {e}") from None
    try:
        n_params = cfg.parameter_count()
    except Exception as e:  # noqa: BLE001  (e.g. an unknown timm model name)
        raise CheckpointError(f"manifest {man_path}: the model cannot be built: {e}") from None
    if n_params > MAX_PARAMS:
        raise CheckpointError(
            f"manifest {man_path} describes a model of {n_params:,} parameters, over the "
            f"{MAX_PARAMS:,} limit"
        )
    blob = path.read_bytes()
    sha = hashlib.sha256(blob).hexdigest()
    if sha != manifest.get("sha256"):
        raise CheckpointError(
            f"checkpoint {path} is corrupted or truncated: sha256 {sha[:12]} != manifest {str(manifest.get('sha256'))[:12]}"
        )
    if expected_sha256 is not None and sha != expected_sha256:
        raise CheckpointError(
            f"checkpoint {path} changed since it was registered: sha256 {sha[:12]} != "
            f"registry {expected_sha256[:12]}"
        )
    try:
        state = load(blob)  # the bytes just verified, not a second read of the file
    except (SafetensorError, OSError) as e:
        raise CheckpointError(f"checkpoint {path} is not a valid safetensors file: {e}") from None
    model = Mobc(cfg)
    expected = model.state_dict()
    missing = set(expected) - set(state)
    extra = set(state) - set(expected)
    if missing or extra:
        raise CheckpointError(
            f"checkpoint {path} does not fit its config: missing {sorted(missing)[:3]}, unexpected {sorted(extra)[:3]}"
        )
    for k, v in state.items():
        if v.shape != expected[k].shape:
            raise CheckpointError(
                f"checkpoint {path}: tensor {k} has shape {tuple(v.shape)}, config needs {tuple(expected[k].shape)}"
            )
        if v.dtype != expected[k].dtype:
            raise CheckpointError(
                f"checkpoint {path}: tensor {k} has dtype {v.dtype}, config needs {expected[k].dtype}"
            )
        if v.is_floating_point() and not torch.isfinite(v).all():
            raise CheckpointError(f"checkpoint {path}: tensor {k} has non-finite values")
    model.load_state_dict(state)
    model.posterior_std = _load_posterior(path, manifest, model)  # type: ignore[assignment]
    model.eval()
    return model, manifest
