"""Export a trained run to a portable directory (``params.npz`` + ``manifest.json``).

``python -m faultquad.export RUN_OR_EXPORT OUT`` (:func:`main`): a PEARL/SAC run's policy
(:func:`export_policy`; :mod:`faultquad.export.inference` runs it with numpy alone), a GrBAL /
ReBAL run's dynamics model (:func:`export_mb_model`, read by :func:`load_mb_model`), optionally
with ONNX graphs (:func:`export_onnx`). The format: docs/architecture.md ("Export format").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import shutil
import sys
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from faultquad import __version__
from faultquad.common.cli import ArgumentParser
from faultquad.envs import robot
from faultquad.envs.layout import OBS_SIZE, OBSERVATION_LAYOUT
from faultquad.export.inference import (
    FORMAT_NAME,
    FORMAT_VERSION,
    MANIFEST_NAME,
    MB_FORMAT_NAME,
    MB_FORMAT_VERSION,
    PARAMS_NAME,
    ExportFormatError,
    Policy,
    resolve_export_dir,
)

DEFAULT_MIN_VAR = 1e-6  # faultquad.agents.pearl.networks.ContextEncoder.min_var default


def flatten_params(params: Mapping[str, Any], prefix: str = "") -> dict[str, np.ndarray]:
    """Flatten a nested (flax) param mapping to ``{"a/b/kernel": array}`` (insertion order)."""
    flat: dict[str, np.ndarray] = {}
    for key, value in params.items():
        name = f"{prefix}/{key}" if prefix else str(key)
        if isinstance(value, Mapping):
            flat.update(flatten_params(value, name))
        else:
            flat[name] = np.asarray(value)
    return flat


def unflatten_params(flat: Mapping[str, Any], prefix: str) -> dict[str, Any]:
    """Inverse of :func:`flatten_params` for the keys under ``prefix/`` (prefix stripped)."""
    tree: dict[str, Any] = {}
    for key, value in flat.items():
        parts = key.split("/")
        if parts[0] != prefix:
            continue
        node = tree
        for p in parts[1:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return tree


def _natural_key(name: str) -> list[Any]:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def dense_layers(flat: Mapping[str, np.ndarray]) -> list[dict[str, Any]]:
    """Ordered Dense layers ``[{"name", "in", "out"}]`` of a flattened MLP.

    Layers are taken in parameter insertion order (flax keeps call order); if that order does
    not chain (out of one = in of the next), natural name order (``Dense_2 < Dense_10``) is
    tried. Raises ValueError if neither chains.
    """
    names = [k[: -len("/kernel")] for k in flat if k.endswith("/kernel")]
    for n in names:
        if f"{n}/bias" not in flat:
            raise ValueError(f"layer {n} has a kernel but no bias")
        if flat[f"{n}/kernel"].ndim != 2:
            raise ValueError(f"layer {n}: kernel must be 2-D, got {flat[f'{n}/kernel'].shape}")
    for order in (names, sorted(names, key=_natural_key)):
        shapes = [flat[f"{n}/kernel"].shape for n in order]
        if all(a[1] == b[0] for a, b in zip(shapes, shapes[1:], strict=False)):
            return [
                {"name": n, "in": int(s[0]), "out": int(s[1])}
                for n, s in zip(order, shapes, strict=True)
            ]
    raise ValueError(f"dense layers {names} do not form a chain")


def _layer_spec(flat: Mapping[str, np.ndarray], prefix: str, hidden: str) -> dict[str, Any]:
    layers = dense_layers(flat)
    if not layers:
        raise ValueError(f"{prefix}: no Dense layers (keys ending in /kernel) in the params")
    for i, layer in enumerate(layers):
        layer["activation"] = hidden if i < len(layers) - 1 else "linear"
    return {"prefix": prefix, "layers": layers, "hidden_activation": hidden}


def _jsonable(x: Any) -> Any:
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return _jsonable(dataclasses.asdict(x))
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if hasattr(x, "__array__"):
        return np.asarray(x).tolist()
    if isinstance(x, (str, int, float, bool)) or x is None:
        return x
    raise TypeError(f"manifest value {x!r} of type {type(x).__name__} is not JSON-serialisable")


def _per_joint(values: Any, name: str) -> list[float]:
    v = np.asarray(values, np.float64).ravel()
    if v.size == 3:
        v = np.tile(v, robot.NUM_LEGS)
    if v.size != robot.NUM_JOINTS:
        raise ValueError(f"manifest action.{name}: need 3 (per kind) or 12 values, got {v.size}")
    return v.tolist()


def _action_spec(m: Mapping[str, Any]) -> dict[str, Any]:
    """The manifest's ``action``, validated and completed (per-joint bounds, J_init, ranges)."""
    action = dict(m.get("action") or {})
    mode = action.get("mode")
    if mode not in ("residual", "absolute", "joint"):
        raise ValueError(f"manifest action.mode must be residual/absolute/joint, got {mode!r}")
    if "bound" not in action:
        if mode != "joint":
            raise ValueError(f"manifest action.bound is required for mode {mode!r}")
        action["bound"] = [0.0] * robot.NUM_JOINTS
    action["bound"] = _per_joint(action["bound"], "bound")
    action["j_init"] = _per_joint(action.get("j_init", robot.J_INIT), "j_init")
    action["joint_range"] = np.asarray(
        action.get("joint_range", robot.JOINT_RANGE), np.float64
    ).tolist()
    action.setdefault("joint_order", list(robot.JOINT_NAMES))
    action.setdefault("torque_limit", np.asarray(robot.TORQUE_LIMIT, np.float64).tolist())  # N·m
    action.setdefault("speed_limit", np.asarray(robot.SPEED_LIMIT, np.float64).tolist())  # rad/s
    action.setdefault("size", robot.NUM_JOINTS)
    action.setdefault("clip", "action to [-1, 1], targets to joint_range")
    return action


def _observation_spec(m: Mapping[str, Any]) -> dict[str, Any]:
    """The manifest's ``observation`` with size, layout and dtype defaults."""
    obs = dict(m.get("observation") or {})
    obs.setdefault("size", OBS_SIZE)
    obs.setdefault("layout", [dict(x) for x in OBSERVATION_LAYOUT])
    obs.setdefault("dtype", "float32")
    return obs


def build_manifest(
    actor_flat: Mapping[str, np.ndarray],
    encoder_flat: Mapping[str, np.ndarray] | None,
    manifest: Mapping[str, Any],
) -> dict[str, Any]:
    """Complete and validate a manifest against the flattened params.

    ``manifest`` must give ``action.mode`` and (for residual/absolute) ``action.bound`` (3 per
    kind or 12 values, rad); it may give ``generator`` (dict or dataclass), ``latent_size``,
    ``observation``, ``observation_normalization`` (``offset``/``scale``, one value per
    observation entry, checked), ``networks.encoder.min_var`` and any extra keys, which are
    kept.
    """
    m: dict[str, Any] = _jsonable(dict(manifest))
    action = _action_spec(m)
    m["action"] = action
    obs = _observation_spec(m)
    m["observation"] = obs
    norm = m.get("observation_normalization")
    if norm is not None:
        for key in ("offset", "scale"):
            if np.asarray(norm.get(key, []), np.float64).shape != (int(obs["size"]),):
                raise ValueError(
                    f"manifest observation_normalization.{key} must have {obs['size']} values"
                )
        norm.setdefault("formula", "(obs - offset) * scale")

    nets_in = dict(m.get("networks") or {})
    actor = _layer_spec(actor_flat, "actor", "relu")
    actor.update(
        input="concat(obs, z)",
        output="mean_log_std",
        deterministic_action="tanh(mean)",
        action_size=int(action["size"]),
    )
    actor.update({k: v for k, v in dict(nets_in.get("actor") or {}).items() if k not in actor})
    nets: dict[str, Any] = {"actor": actor}
    latent = 0
    if encoder_flat:
        enc = _layer_spec(encoder_flat, "encoder", "relu")
        enc_in = dict(nets_in.get("encoder") or {})
        latent = enc["layers"][-1]["out"] // 2
        enc.update(
            output="mu_var",
            var_transform="softplus",
            min_var=float(enc_in.get("min_var", DEFAULT_MIN_VAR)),
            posterior="product_of_gaussians",
            context_dim=enc["layers"][0]["in"],
        )
        enc.update({k: v for k, v in enc_in.items() if k not in enc})
        nets["encoder"] = enc
    m["networks"] = nets
    if "latent_size" in m and int(m["latent_size"]) != latent:
        raise ValueError(
            f"manifest latent_size {m['latent_size']} != encoder's {latent} "
            "(pass encoder_params for latent_size > 0)"
        )
    m["latent_size"] = latent
    in_size = actor["layers"][0]["in"]
    if in_size != int(obs["size"]) + latent:
        raise ValueError(f"actor input {in_size} != obs {obs['size']} + latent {latent}")
    if actor["layers"][-1]["out"] != 2 * int(action["size"]):
        raise ValueError(
            f"actor output {actor['layers'][-1]['out']} != 2 * action size {action['size']}"
        )
    m.setdefault("generator", None)
    m["format"] = FORMAT_NAME
    m["format_version"] = FORMAT_VERSION
    m["package_version"] = __version__
    return m


def _unwrap(params: Any) -> Mapping[str, Any]:
    if hasattr(params, "unfreeze"):
        params = params.unfreeze()
    if not isinstance(params, Mapping):
        raise TypeError(f"params must be a nested mapping, got {type(params).__name__}")
    return params


def export_policy(
    out_dir: str | os.PathLike[str],
    actor_params: Any,
    encoder_params: Any | None,
    manifest: Mapping[str, Any],
    overwrite: bool = False,
    export_format: str = "npz",
) -> Path:
    """Write ``params.npz`` and ``manifest.json`` into ``out_dir``; returns its path.

    ``out_dir`` must not be an existing non-empty directory unless ``overwrite``; it is written
    to a temporary sibling directory first and renamed into place, so a failed export leaves
    nothing half-written. ``encoder_params`` is None (or empty) for plain SAC (latent size 0).
    ``export_format="onnx"`` adds the ONNX graphs (:func:`onnx_graphs`) and manifest ``onnx``.
    """
    _check_format(export_format)
    out = _check_out_dir(out_dir, overwrite)
    actor_flat = flatten_params(_unwrap(actor_params))
    encoder_flat = flatten_params(_unwrap(encoder_params)) if encoder_params else None
    full = build_manifest(actor_flat, encoder_flat, manifest)
    arrays = {f"actor/{k}": v for k, v in actor_flat.items()}
    if encoder_flat:
        arrays.update({f"encoder/{k}": v for k, v in encoder_flat.items()})
    full.pop("onnx", None)  # a manifest read back from an export names its graphs
    files: dict[str, bytes] = {}
    if export_format == "onnx":
        files, full["onnx"] = onnx_graphs(full, arrays)
    return _write_export_dir(out, arrays, full, files)


def _check_out_dir(out_dir: str | os.PathLike[str], overwrite: bool) -> Path:
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"export path {out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"export directory {out} exists and is not empty (overwrite=True)")
    return out


def _write_export_dir(
    out: Path,
    arrays: Mapping[str, np.ndarray],
    manifest: Any,
    files: Mapping[str, bytes] | None = None,
) -> Path:
    """``params.npz`` + ``manifest.json`` (+ ``files``: name -> contents) into a temporary
    sibling, then renamed into place."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp's 0700 would make the export private
    try:
        with (tmp / PARAMS_NAME).open("wb") as f:
            np.savez(f, **arrays)
        (tmp / MANIFEST_NAME).write_text(_manifest_text(manifest), encoding="utf-8")
        for name, data in (files or {}).items():
            (tmp / name).write_bytes(data)
        old = None
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.replace(out, old / "x")
        os.replace(tmp, out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _manifest_text(manifest: Any) -> str:
    return json.dumps(manifest, indent=2) + "\n"


# --------------------------------------------------------------------------- ONNX

FORMATS = ("npz", "onnx")
ONNX_OPSET = 17  # Split takes its sizes as an input (13+); loads in onnxruntime >= 1.13
ONNX_FILES = {"actor": "actor.onnx", "encoder": "encoder.onnx"}
BATCH_DIM = "batch"
DEPLOY_INSTALL = 'pip install "faultquad[deploy]"'
_ONNX_ACTIVATIONS = {"relu": "Relu", "tanh": "Tanh", "linear": None}
_MB_NOT_ONNX = (
    "a GrBAL/ReBAL dynamics model (format {fmt!r}) has no policy network to convert to ONNX: "
    "its actions come from sampling MPC on the learned model; evaluate it with python -m "
    "faultquad.evaluate (ONNX export is for policy exports)"
)


def _check_format(export_format: str) -> None:
    if export_format not in FORMATS:
        raise ValueError(f"export format must be one of {FORMATS}, got {export_format!r}")


def _import_onnx() -> Any:
    """The ``onnx`` package, or an ImportError that says how to install it."""
    try:
        import onnx
    except ImportError as e:
        raise ImportError(
            f"ONNX export needs the onnx package, which is not installed: {DEPLOY_INSTALL} ({e})"
        ) from e
    return onnx


class _Graph:
    """The nodes and float32 initializers of an ONNX graph being built."""

    def __init__(self, onnx: Any) -> None:
        self.onnx = onnx
        self.nodes: list[Any] = []
        self.initializers: list[Any] = []

    def const(self, name: str, value: Any, dtype: Any = np.float32) -> str:
        arr = np.asarray(value, dtype)
        self.initializers.append(self.onnx.numpy_helper.from_array(arr, name))
        return name

    def op(
        self, op_type: str, inputs: Sequence[str], outputs: Sequence[str] = (), **attrs: Any
    ) -> list[str]:
        """Append a node; unnamed outputs get a fresh name. Returns the output names."""
        i = len(self.nodes)
        outs = list(outputs) or [f"{op_type.lower()}_{i}"]
        node = self.onnx.helper.make_node(op_type, list(inputs), outs, f"{op_type}_{i}", **attrs)
        self.nodes.append(node)
        return outs

    def mlp(self, spec: Mapping[str, Any], weights: Sequence[tuple[Any, Any]], x: str) -> str:
        """Gemm (+ activation) per layer of a manifest network ``spec`` with ``weights``."""
        prefix = spec.get("prefix", "net")
        for layer, (w, b) in zip(spec["layers"], weights, strict=True):
            act = layer.get("activation", "linear")
            if act not in _ONNX_ACTIVATIONS:
                raise ExportFormatError(f"{prefix} layer {layer['name']}: no ONNX op for {act!r}")
            name = f"{prefix}/{layer['name']}"
            (x,) = self.op(
                "Gemm", [x, self.const(f"{name}/kernel", w), self.const(f"{name}/bias", b)]
            )
            if _ONNX_ACTIVATIONS[act]:
                (x,) = self.op(_ONNX_ACTIVATIONS[act], [x])
        return x

    def split_halves(self, x: str, half: int, names: Sequence[str]) -> list[str]:
        """Split the last axis of ``x`` (batch, 2 * half) into two (batch, half) tensors."""
        sizes = self.const(f"{x}_split_sizes", [half, half], np.int64)
        return self.op("Split", [x, sizes], names, axis=1)

    def model(
        self,
        name: str,
        inputs: Sequence[tuple[str, int]],
        outputs: Sequence[tuple[str, int]],
        doc: str,
    ) -> bytes:
        """The checked, serialised model of this graph (float32 io, dynamic batch)."""
        helper, fl = self.onnx.helper, self.onnx.TensorProto.FLOAT

        def io(specs: Sequence[tuple[str, int]]) -> list[Any]:
            return [helper.make_tensor_value_info(n, fl, [BATCH_DIM, size]) for n, size in specs]

        graph = helper.make_graph(
            self.nodes, name, io(inputs), io(outputs), self.initializers, doc_string=doc
        )
        opsets = [helper.make_opsetid("", ONNX_OPSET)]
        model = helper.make_model(
            graph,
            opset_imports=opsets,
            ir_version=helper.find_min_ir_version_for(opsets),
            producer_name="faultquad",
            producer_version=__version__,
            doc_string=doc,
        )
        self.onnx.checker.check_model(model, full_check=True)
        return model.SerializeToString()


def _io_entry(specs: Sequence[tuple[str, int]]) -> list[dict[str, Any]]:
    return [{"name": n, "shape": [BATCH_DIM, size], "dtype": "float32"} for n, size in specs]


def onnx_graphs(
    manifest: Mapping[str, Any], arrays: Mapping[str, np.ndarray]
) -> tuple[dict[str, bytes], dict[str, Any]]:
    """ONNX models of a policy export (its manifest and ``params.npz`` arrays): ``({file name:
    serialised model}, the manifest's ``onnx`` entry)``.

    The manifest and arrays are validated as :class:`~faultquad.export.inference.Policy` reads them,
    so the graphs compute what it computes (float32): the actor ``action = tanh(mean)``,
    ``mean`` and ``log_std`` (clipped to ``networks.actor.log_std_min/max``, default -20 / 2)
    of raw ``obs`` and ``z``; the encoder :meth:`~faultquad.export.inference.Policy.encode`'s
    ``(mu, var)`` of ``context`` rows. ExportFormatError for a dynamics-model export.
    """
    onnx = _import_onnx()
    if manifest.get("format") == MB_FORMAT_NAME:
        raise ExportFormatError(_MB_NOT_ONNX.format(fmt=MB_FORMAT_NAME))
    policy = Policy(manifest, arrays)
    nets = manifest["networks"]
    obs_n, act_n, latent = policy.obs_size, policy.action_size, policy.latent_size
    lo, hi = policy.log_std_bounds

    g = _Graph(onnx)
    inputs = [("obs", obs_n)] + ([("z", latent)] if latent else [])
    outputs = [("action", act_n), ("mean", act_n), ("log_std", act_n)]
    (x,) = g.op("Sub", ["obs", g.const("obs_offset", policy.obs_offset)])
    (x,) = g.op("Mul", [x, g.const("obs_scale", policy.obs_scale)])
    if latent:
        (x,) = g.op("Concat", [x, "z"], axis=1)
    out = g.mlp(nets["actor"], policy.actor.weights, x)
    mean, raw = g.split_halves(out, act_n, ["mean", "raw_log_std"])
    g.op("Clip", [raw, g.const("log_std_min", lo), g.const("log_std_max", hi)], ["log_std"])
    g.op("Tanh", [mean], ["action"])
    computes = (
        "action = tanh(mean); mean, log_std = split(mlp(concat((obs - offset) * scale"
        f"{', z' if latent else ''}))); log_std clipped to [log_std_min, log_std_max]"
    )
    files = {ONNX_FILES["actor"]: g.model("faultquad_actor", inputs, outputs, computes)}
    entry: dict[str, Any] = {
        "opset": ONNX_OPSET,
        "dtype": "float32",
        "actor": {
            "file": ONNX_FILES["actor"],
            "inputs": _io_entry(inputs),
            "outputs": _io_entry(outputs),
            "computes": computes,
            "observation": "raw; normalised inside the graph (observation_normalization)",
            "log_std_min": lo,
            "log_std_max": hi,
        },
    }
    if policy.encoder is not None:
        g = _Graph(onnx)
        inputs, outputs = [("context", policy.context_dim)], [("mu", latent), ("var", latent)]
        out = g.mlp(nets["encoder"], policy.encoder.weights, "context")
        _, raw = g.split_halves(out, latent, ["mu", "raw_var"])
        (sp,) = g.op("Softplus", [raw])
        g.op("Add", [sp, g.const("min_var", policy.min_var)], ["var"])
        computes = (
            "per-transition Gaussian: mu, raw = split(mlp(context)); var = softplus(raw) + "
            "min_var; combine transitions with the product of Gaussians outside the graph"
        )
        files[ONNX_FILES["encoder"]] = g.model("faultquad_encoder", inputs, outputs, computes)
        entry["encoder"] = {
            "file": ONNX_FILES["encoder"],
            "inputs": _io_entry(inputs),
            "outputs": _io_entry(outputs),
            "computes": computes,
            "context": "rows as faultquad.export.inference.Policy.context builds them, "
            "concat(norm(s), a, r[, norm(s')]): observations normalised before the graph, not "
            "inside it",
            "min_var": policy.min_var,
        }
    return files, entry


def _read_export(path: str | os.PathLike[str]) -> tuple[Path, dict[str, Any], dict[str, Any]]:
    """(directory, manifest, arrays) of an export directory (or its manifest / params file)."""
    d = resolve_export_dir(path)
    try:
        manifest = json.loads((d / MANIFEST_NAME).read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise ExportFormatError(f"{d / MANIFEST_NAME}: not valid JSON ({e})") from e
    try:
        with np.load(d / PARAMS_NAME, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
    except (OSError, ValueError, EOFError) as e:  # truncated, empty or not an npz archive
        raise ExportFormatError(f"{d / PARAMS_NAME}: not a readable .npz archive ({e})") from e
    return d, manifest, arrays


def _umask() -> int:
    """The process's umask (read by setting it and putting it back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _replace_file(path: Path, data: bytes) -> None:
    """Write ``path`` through a temporary sibling, so it is never half-written (with the
    umask's normal file mode, not mkstemp's 0600)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def export_onnx(
    export_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str] | None = None,
    overwrite: bool = False,
) -> Path:
    """Add ONNX graphs (:func:`onnx_graphs`) to an existing policy export; returns the export.

    ``out_dir`` None: in place (the ``.onnx`` files first, then ``manifest.json`` with its
    ``onnx`` entry; params.npz is untouched). Otherwise a new export directory, written as
    :func:`export_policy` writes one (``overwrite`` as there).
    """
    d, manifest, arrays = _read_export(export_dir)
    files, manifest["onnx"] = onnx_graphs(manifest, arrays)
    if out_dir is not None:
        return _write_export_dir(_check_out_dir(out_dir, overwrite), arrays, manifest, files)
    for name, data in files.items():
        _replace_file(d / name, data)
    _replace_file(d / MANIFEST_NAME, _manifest_text(manifest).encode("utf-8"))
    return d


# --------------------------------------------------------------------------- GrBAL / ReBAL

NORMALIZER_FIELDS = ("obs_mean", "obs_std", "act_mean", "act_std", "delta_mean", "delta_std")


def build_mb_manifest(
    model_flat: Mapping[str, np.ndarray], manifest: Mapping[str, Any]
) -> dict[str, Any]:
    """Complete a GrBAL/ReBAL manifest (``train_mb.manifest_for`` + ``checkpoint_iteration``)
    with the model architecture, the normaliser's description and the format fields."""
    m: dict[str, Any] = _jsonable(dict(manifest))
    method = m.get("method")
    if method not in ("grbal", "rebal"):
        raise ValueError(f"manifest method must be grbal or rebal, got {method!r}")
    for key in ("env", "mpc", method):
        if not isinstance(m.get(key), dict):
            raise ValueError(f"manifest {key!r} (the run's {key} config) is missing")
    m["action"] = _action_spec(m)
    m["observation"] = _observation_spec(m)
    m.pop("controller", None)  # the run's loader; an export is read by load_mb_model
    m.pop("num_seeds", None)  # the run's; an export holds one model (its seed_index)
    norm_in = "concat((s - obs_mean) / obs_std, (a - act_mean) / act_std)"
    model: dict[str, Any] = {
        "prefix": "model",
        "arrays": {k: list(np.shape(v)) for k, v in model_flat.items()},
    }
    if method == "grbal":
        model.update(_layer_spec(model_flat, "model", "relu"))
        model.update(type="mlp", module="faultquad.agents.mb.dynamics.DynamicsMLP", input=norm_in)
    else:
        head = {k[len("params/head/") :]: v for k, v in model_flat.items()
                if k.startswith("params/head/")}  # fmt: skip
        cell = m[method].get("lstm_size")
        model.update(
            type="lstm_reader+mlp_head",
            module="faultquad.agents.mb.rebal.ReBALModel",
            lstm={
                "prefix": "model/params/cell",
                "cell": "flax.linen.OptimizedLSTMCell",
                "size": cell,
                "input": "concat(norm(s), norm(a), (s' - s - delta_mean) / delta_std)",
            },
            head={
                **_layer_spec(head, "model/params/head", "relu"),
                "input": f"concat(h, {norm_in})",
            },
        )
    model["output"] = "normalised delta: s' = s + out * delta_std + delta_mean"
    m["model"] = model
    m["normalizer"] = {
        "prefix": "norm",
        "fields": list(NORMALIZER_FIELDS),
        "inputs": norm_in,
        "delta": "(s' - s - delta_mean) / delta_std",
    }
    m["format"] = MB_FORMAT_NAME
    m["format_version"] = MB_FORMAT_VERSION
    m["package_version"] = __version__
    return m


def export_mb_model(
    out_dir: str | os.PathLike[str],
    params: Any,
    manifest: Mapping[str, Any],
    overwrite: bool = False,
) -> Path:
    """Write a GrBAL/ReBAL dynamics-model export: ``params`` (``train_mb.MBParams``: model
    params + :class:`~faultquad.agents.mb.dynamics.Normalizer`) and the completed manifest."""
    out = _check_out_dir(out_dir, overwrite)
    model_flat = flatten_params(_unwrap(params.model))
    full = build_mb_manifest(model_flat, manifest)
    arrays = {f"model/{k}": v for k, v in model_flat.items()}
    arrays.update({f"norm/{f}": np.asarray(getattr(params.norm, f)) for f in NORMALIZER_FIELDS})
    return _write_export_dir(out, arrays, full)


def load_mb_model(path: str | os.PathLike[str]) -> tuple[dict[str, Any], Any]:
    """``(manifest, train_mb.MBParams)`` of a dynamics-model export (ExportFormatError if it is
    something else)."""
    from faultquad.agents.mb.dynamics import Normalizer
    from faultquad.agents.mb.train import MBParams

    d, manifest, arrays = _read_export(path)
    if manifest.get("format") != MB_FORMAT_NAME:
        raise ExportFormatError(
            f"{d}: manifest format is {manifest.get('format')!r}, not a dynamics-model export "
            f"({MB_FORMAT_NAME!r})"
        )
    if int(manifest.get("format_version", -1)) > MB_FORMAT_VERSION:
        raise ExportFormatError(
            f"{d}: format_version {manifest.get('format_version')} is newer than this reader "
            f"({MB_FORMAT_VERSION})"
        )
    missing = [f"norm/{f}" for f in NORMALIZER_FIELDS if f"norm/{f}" not in arrays]
    model = unflatten_params(arrays, "model")
    if missing or not model:
        raise ExportFormatError(f"{d / PARAMS_NAME}: missing {missing or 'model/ arrays'}")
    norm = Normalizer(**{f: arrays[f"norm/{f}"] for f in NORMALIZER_FIELDS})
    return manifest, MBParams(model=model, norm=norm)


def _one_model(args: argparse.Namespace, what: str) -> bool:
    """Whether ``--seed-index`` is 0, as it must be for a source of one model (else says so)."""
    if args.seed_index != 0:
        print(
            f"error: {what} has one model; --seed-index {args.seed_index} must be 0",
            file=sys.stderr,
        )
    return args.seed_index == 0


def _main_mb(args: argparse.Namespace) -> int:
    """The CLI for a GrBAL/ReBAL run: a dynamics-model export of its newest checkpoint."""
    from faultquad.agents.mb import train as train_mb

    if args.export_format == "onnx":
        print(f"error: {_MB_NOT_ONNX.format(fmt=MB_FORMAT_NAME)}", file=sys.stderr)
        return 2
    try:
        _, params, manifest = train_mb.load_mb_controller(
            args.run_dir, step=args.step, seed_index=args.seed_index
        )
    except FileNotFoundError as e:
        print(f"error: no checkpoint in {args.run_dir}: {e}", file=sys.stderr)
        return 2
    except (ValueError, RuntimeError) as e:
        print(f"error: cannot load {args.run_dir}: {e}", file=sys.stderr)
        return 2
    try:
        out = export_mb_model(args.out, params, manifest, args.overwrite)
    except (FileExistsError, ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(
        f"exported the {manifest['method']} dynamics model of {args.run_dir} "
        f"(seed {args.seed_index}) -> {out}"
    )
    return 0


def _training_extras(run_dir: Path) -> dict[str, Any]:
    """Network settings of a run (its ``config.json`` ``agent``) that inference and evaluation
    need beyond the arrays: encoder min_var, context size and layout, actor log-std bounds."""
    path = run_dir / "config.json"
    if not path.is_file():
        return {}
    try:
        agent = json.loads(path.read_text(encoding="utf-8")).get("agent") or {}
    except (ValueError, AttributeError):
        return {}
    enc = {
        k: agent[k] for k in ("min_var", "context_size", "use_next_obs_in_context") if k in agent
    }
    actor = {k: agent[k] for k in ("log_std_min", "log_std_max") if k in agent}
    return {"networks": {"encoder": enc, "actor": actor}}


def _is_export_dir(path: Path) -> bool:
    """An export directory, not a run (the test ``faultquad.evaluate`` uses for a source)."""
    return (
        not (path / "config.json").is_file()
        and (path / MANIFEST_NAME).is_file()
        and (path / PARAMS_NAME).is_file()
    )


def _main_convert(args: argparse.Namespace) -> int:
    """The CLI for an existing export: a copy of it with the ONNX graphs added."""
    if args.step is not None:
        print(f"error: {args.run_dir} is an export, not a run; --step needs a run", file=sys.stderr)
        return 2
    if args.export_format != "onnx":
        print(
            f"error: {args.run_dir} is already an export; pass --format onnx to write a copy "
            "with ONNX graphs, or give a training run directory",
            file=sys.stderr,
        )
        return 2
    if not _one_model(args, "an export"):
        return 2
    try:
        out = export_onnx(args.run_dir, args.out, args.overwrite)
    except (FileExistsError, FileNotFoundError, ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"converted {args.run_dir} -> {out} ({_onnx_note(out)})")
    return 0


def _onnx_note(out: Path) -> str:
    return " + ".join(["npz", *(f for f in ONNX_FILES.values() if (out / f).is_file())])


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m faultquad.export RUN_DIR OUT [--seed-index K] [--step ITERATION]
    [--overwrite] [--format npz|onnx]``; exit 2 on a run without a checkpoint (or without
    checkpoint ITERATION: the message names those it holds), a bad seed index, an unusable OUT,
    ``--step`` for an export, or ``--format onnx`` without the onnx package or for a GrBAL/ReBAL
    model."""
    parser = ArgumentParser(
        prog="python -m faultquad.export",
        description="Export a training run's policy for numpy-only inference (a GrBAL/ReBAL "
        "run: its dynamics model and normaliser), optionally with ONNX graphs.",
    )
    parser.add_argument(
        "run_dir",
        type=Path,
        metavar="RUN_OR_EXPORT",
        help="training run directory (with a checkpoint), or a policy export to convert with "
        "--format onnx",
    )
    parser.add_argument("out", type=Path, help="export directory to create")
    parser.add_argument(
        "--seed-index", type=int, default=0, help="which trained seed of a multi-seed run"
    )
    parser.add_argument(
        "--step",
        type=int,
        default=None,
        metavar="ITERATION",
        help="the checkpoint to export, by its training iteration (default: the newest)",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing export")
    parser.add_argument(
        "--format",
        dest="export_format",
        choices=FORMATS,
        default="npz",
        help="npz (default): params.npz + manifest.json for numpy inference; onnx: also "
        f"actor.onnx (+ encoder.onnx) for deployment ({DEPLOY_INSTALL})",
    )
    args = parser.parse_args(argv)
    if args.step is not None and args.step < 0:
        parser.error(f"--step {args.step}: a checkpoint's training iteration is >= 0")
    if not args.run_dir.is_dir():
        parser.error(f"RUN_OR_EXPORT {args.run_dir} is not a directory")
    is_export = _is_export_dir(args.run_dir)
    run, out = args.run_dir.resolve(), args.out.resolve()
    if out == run or run in out.parents:
        what = "export" if is_export else "run"
        print(f"error: OUT {args.out} must lie outside the {what} directory", file=sys.stderr)
        return 2
    if out.exists() and not out.is_dir():
        print(f"error: OUT {args.out} exists and is not a directory", file=sys.stderr)
        return 2
    if args.export_format == "onnx":
        try:
            _import_onnx()  # before loading any checkpoint
        except ImportError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    if is_export:
        return _main_convert(args)
    from faultquad.agents.mb.train import is_mb_run

    if is_mb_run(args.run_dir):
        return _main_mb(args)
    try:
        from faultquad.agents.pearl.train import load_run_policy
    except ImportError as e:
        print(
            f"error: faultquad.agents.pearl.train.load_run_policy is not available ({e})",
            file=sys.stderr,
        )
        return 2
    try:
        actor_params, encoder_params, manifest = load_run_policy(
            args.run_dir, args.seed_index, args.step
        )
    except FileNotFoundError as e:
        print(f"error: no checkpoint in {args.run_dir}: {e}", file=sys.stderr)
        return 2
    except (ValueError, RuntimeError) as e:  # bad --seed-index, unreadable checkpoint
        print(f"error: cannot load {args.run_dir}: {e}", file=sys.stderr)
        return 2
    manifest = dict(manifest)
    if "observation_normalization" not in manifest:
        print(
            "warning: the run's manifest has no observation_normalization; the export will feed "
            "raw observations to the networks",
            file=sys.stderr,
        )
    extras = _training_extras(args.run_dir)
    if extras:
        nets_in = dict(manifest.get("networks") or {})
        for k, v in extras["networks"].items():
            nets_in[k] = {**v, **dict(nets_in.get(k) or {})}
        manifest["networks"] = nets_in
    try:
        out = export_policy(
            args.out, actor_params, encoder_params, manifest, args.overwrite, args.export_format
        )
    except (FileExistsError, ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    at = manifest.get("checkpoint_iteration")
    print(
        f"exported {args.run_dir} (seed {args.seed_index}, iteration {at}) -> {out} "
        f"({_onnx_note(out)})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
