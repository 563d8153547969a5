"""Exported dense-model checkpoints: a folder with ``params.npz`` and ``model.json``.

This is the format of the committed checkpoint (``smdjax/dense/checkpoints/<name>/``) and of
every exported training stage: plain numpy arrays keyed by their path in the NNX state
(``sa/0/mlp/layers/0/kernel``), plus a JSON file with the network config, free metadata (how it
was trained, measured metrics) and the SHA-256 of ``params.npz``. It loads with numpy alone, on
any JAX version and device. Resumable training state uses orbax instead (see
:mod:`smdjax.dense.train`).

Loading validates everything and raises :class:`CheckpointError` with the reason: missing files,
unreadable JSON, a checksum mismatch (corrupt or truncated ``params.npz``), missing or extra
arrays, or arrays whose shapes do not match the network config.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from smdjax.dense.network import NetworkConfig, PointNet2, make_network

FORMAT_VERSION = "smdjax.dense.checkpoint/1"
PARAMS_FILE = "params.npz"
META_FILE = "model.json"
# The checkpoints committed with the package (one folder each), and the one load_model() uses by default.
PACKAGED_CHECKPOINTS = Path(__file__).resolve().parent / "checkpoints"
DEFAULT_CHECKPOINT = PACKAGED_CHECKPOINTS / "default"


class CheckpointError(RuntimeError):
    """A dense-model checkpoint is missing, corrupt or does not match its config."""


def _key(path) -> str:
    return "/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path)


def flatten_params(model: PointNet2) -> dict[str, np.ndarray]:
    """``{path: array}`` of every parameter of ``model``."""
    _, state = nnx.split(model)
    pure = nnx.to_pure_dict(state)
    flat, _ = jax.tree_util.tree_flatten_with_path(pure)
    return {_key(path): np.asarray(leaf) for path, leaf in flat}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_model(path: str | Path, model: PointNet2, metadata: dict | None = None) -> Path:
    """Write ``model`` to the folder ``path`` (atomically replaced). Returns the folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=path.name + ".tmp", dir=path.parent))
    try:
        params = flatten_params(model)
        np.savez(tmp / PARAMS_FILE, **params)
        meta = {
            "format": FORMAT_VERSION,
            "network": model.config.to_dict(),
            "params_sha256": _sha256(tmp / PARAMS_FILE),
            "num_parameters": int(sum(v.size for v in params.values())),
            "metadata": metadata or {},
        }
        (tmp / META_FILE).write_text(json.dumps(meta, indent=2, sort_keys=True))
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def read_metadata(path: str | Path | None) -> dict:
    """The parsed ``model.json`` of a checkpoint (``path``: see :func:`resolve_checkpoint`; raises
    :class:`CheckpointError`)."""
    path = resolve_checkpoint(path)
    meta_path = path / META_FILE
    if not path.is_dir():
        raise CheckpointError(f"dense checkpoint {path}: folder does not exist")
    if not meta_path.is_file():
        raise CheckpointError(f"dense checkpoint {path}: {META_FILE} is missing")
    try:
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"dense checkpoint {path}: {META_FILE} is not valid JSON ({e})") from e
    if meta.get("format") != FORMAT_VERSION:
        raise CheckpointError(f"dense checkpoint {path}: format {meta.get('format')!r}, expected {FORMAT_VERSION!r}")
    return meta


def packaged_checkpoints() -> tuple[str, ...]:
    """Names of the checkpoints committed with the package (folders of :data:`PACKAGED_CHECKPOINTS`)."""
    return tuple(sorted(p.name for p in PACKAGED_CHECKPOINTS.iterdir() if (p / META_FILE).is_file()))


def resolve_checkpoint(checkpoint: str | Path | None) -> Path:
    """The folder of ``checkpoint``: ``None`` or ``"default"`` (:data:`DEFAULT_CHECKPOINT`), an existing
    folder, or the name of a packaged checkpoint (:func:`packaged_checkpoints`, e.g. ``"sim_gpu_offset96"``).

    Raises:
      CheckpointError: none of these, naming the packaged checkpoints.
    """
    if checkpoint is None or str(checkpoint) == "default":
        return DEFAULT_CHECKPOINT
    path = Path(checkpoint)
    if path.is_dir():
        return path
    if path.name == str(checkpoint) and (PACKAGED_CHECKPOINTS / path.name).is_dir():
        return PACKAGED_CHECKPOINTS / path.name
    raise CheckpointError(
        f"dense checkpoint {checkpoint}: folder does not exist and no packaged checkpoint has that name"
        f" (packaged: {', '.join(packaged_checkpoints())})"
    )


def load_model(path: str | Path | None = None) -> PointNet2:
    """Load a checkpoint (``path``: see :func:`resolve_checkpoint`; default: the committed one) into a
    :class:`PointNet2`.

    Raises:
      CheckpointError: missing folder or files, invalid JSON, checksum mismatch, missing, extra or
        misshapen arrays.
    """
    path = resolve_checkpoint(path)
    meta = read_metadata(path)
    params_path = path / PARAMS_FILE
    if not params_path.is_file():
        raise CheckpointError(f"dense checkpoint {path}: {PARAMS_FILE} is missing")
    digest = _sha256(params_path)
    if digest != meta.get("params_sha256"):
        raise CheckpointError(
            f"dense checkpoint {path}: {PARAMS_FILE} is corrupt (sha256 {digest[:12]}... does not match"
            f" {str(meta.get('params_sha256'))[:12]}... recorded in {META_FILE})"
        )
    try:
        config = NetworkConfig.from_dict(meta["network"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"dense checkpoint {path}: invalid network config ({e})") from e
    try:
        with np.load(params_path) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:
        raise CheckpointError(f"dense checkpoint {path}: cannot read {PARAMS_FILE} ({e})") from e
    # shapes only: every parameter is replaced from the file below, so the random initialisation
    # (~7-15 s of eager op dispatch on CPU) is never run
    model = nnx.eval_shape(lambda: make_network(config, seed=0))
    graphdef, state = nnx.split(model)
    pure = nnx.to_pure_dict(state)
    flat, treedef = jax.tree_util.tree_flatten_with_path(pure)
    expected = {_key(p): leaf for p, leaf in flat}
    missing = sorted(set(expected) - set(arrays))
    extra = sorted(set(arrays) - set(expected))
    if missing or extra:
        raise CheckpointError(
            f"dense checkpoint {path}: parameters do not match the config (missing {missing[:3]}, extra {extra[:3]})"
        )
    leaves = []
    for p, leaf in flat:
        k = _key(p)
        if arrays[k].shape != leaf.shape:
            raise CheckpointError(
                f"dense checkpoint {path}: {k} has shape {arrays[k].shape}, config expects {leaf.shape}"
            )
        leaves.append(jnp.asarray(arrays[k], leaf.dtype))
    nnx.replace_by_pure_dict(state, jax.tree_util.tree_unflatten(treedef, leaves))
    model = nnx.merge(graphdef, state)
    calibration = meta.get("metadata", {}).get("calibration")
    if calibration is not None:
        from smdjax.dense.calibration import Calibration

        try:
            model.calibration = Calibration.from_dict(calibration)
        except (KeyError, TypeError, ValueError) as e:
            raise CheckpointError(f"dense checkpoint {path}: invalid calibration in {META_FILE} ({e})") from e
    return model


def update_metadata(path: str | Path, **entries) -> None:
    """Set ``entries`` in the ``metadata`` of a checkpoint's ``model.json`` (parameters untouched,
    so the checksum still holds); used to store a fitted calibration. ``path``: see :func:`resolve_checkpoint`."""
    path = resolve_checkpoint(path)
    meta = read_metadata(path)
    meta["metadata"] = {**meta.get("metadata", {}), **entries}
    (path / META_FILE).write_text(json.dumps(meta, indent=2, sort_keys=True))


def with_config(model: PointNet2, config: NetworkConfig) -> PointNet2:
    """``model``'s parameters in a network of another ``config`` with the same parameter shapes
    (e.g. another ``sampler``: the old sequential FPS beside the blocked one)."""
    other = nnx.eval_shape(lambda: make_network(config, seed=0))
    graphdef, state = nnx.split(other)
    nnx.replace_by_pure_dict(state, nnx.to_pure_dict(nnx.split(model)[1]))
    out = nnx.merge(graphdef, state)
    if getattr(model, "calibration", None) is not None:
        out.calibration = model.calibration
    return out
