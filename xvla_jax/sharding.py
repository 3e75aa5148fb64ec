"""Device mesh and parameter/batch shardings from config data (big_vision/MaxText style).

The model names logical axes only (`out_sharding` metadata: "embed", "mlp", "heads", ...; stacked layers add a
leading "layers"). A rules table maps each logical name to mesh axes; this module turns the model's logical
specs into `NamedSharding`s with two safety nets (openpi/big_vision): tensors under `min_bytes` are replicated,
and a dimension not divisible by its mesh axes is left unsharded. Each decision can be reported at start-up.

    mesh = make_mesh([("data", -1), ("fsdp", 1), ("tensor", 1)])      # -1: the remaining devices, Auto axes
    shardings = param_shardings(logical_specs(abstract_params), mesh, DEFAULT_RULES)
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import jax
import numpy as np
from flax import nnx
from jax.sharding import AxisType, Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from xvla_jax import pytree
from xvla_jax.models import domain as _domain

MESH_AXES = ("data", "fsdp", "tensor")
# Logical name → mesh axes. Batch over (data, fsdp) (FSDP shards the batch like data parallelism); weights'
# model dim over fsdp, their wide dims over tensor; per-domain tables and prompts replicated along "domain"
# (small, gathered per sample: a table whose embed dim is on fsdp, gathered by a batch sharded over fsdp too,
# raises DuplicateSpecError).
DEFAULT_RULES: tuple[tuple[str, Any], ...] = (
    ("batch", ("data", "fsdp")),
    ("embed", "fsdp"),
    ("mlp", "tensor"),
    ("heads", "tensor"),
    ("kv", None),
    ("vocab", "tensor"),
    ("domain", None),
    ("prompt", None),
    ("layers", None),
    ("seq", None),
)
# Activation hints (`layers.constrain`) use their own table: the residual stream is sharded over the batch only;
# mapping its "embed" onto fsdp like the weights would duplicate the fsdp axis (batch already uses it).
DEFAULT_ACTIVATION_RULES: tuple[tuple[str, Any], ...] = (
    ("batch", ("data", "fsdp")),
    ("seq", None),
    ("embed", None),
    ("mlp", "tensor"),
    ("heads", "tensor"),
    ("kv", None),
)
DEFAULT_MIN_BYTES = 1 << 18  # 256 KiB: smaller tensors are replicated (norms, biases, tiny tables)
REPORT_MIN_BYTES = 1 << 20
# Per-domain tables are gathered per sample (`table[domain_id]` with a batch-sharded id): sharding their model
# dim makes GSPMD replicate them at every step ("involuntary full rematerialization"); they are small (0.9B: 8.8 MB
# action encoder), so they are replicated by path (docs/sharding.md).
DEFAULT_REPLICATE: tuple[str, ...] = tuple("^" + re.escape(m) + r"\." for m in _domain.DOMAIN_MODULES)


def make_mesh(axes: Sequence[Sequence[Any]] | Mapping[str, int], devices: Sequence[jax.Device] | None = None) -> Mesh:
    """Mesh from `[(name, size), ...]` (one size may be -1 = the remaining devices), always Auto axis types.

    jax 0.10's `jax.make_mesh` defaults to Explicit axes, under which FSDP-sharded weights times a batch sharded
    over the same axis fail in `dot_general` and per-domain gathers need explicit out-shardings; on Auto axes
    GSPMD inserts the all-gathers (docs/sharding.md).
    """
    items = list(axes.items()) if isinstance(axes, Mapping) else [tuple(a) for a in axes]
    names = [str(n) for n, _ in items]
    sizes = [int(s) for _, s in items]
    if len(set(names)) != len(names):
        raise ValueError(f"mesh: duplicate axis names in {items}")
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices)
    fills = [i for i, s in enumerate(sizes) if s == -1]
    if len(fills) > 1 or any(s == 0 or s < -1 for s in sizes):
        raise ValueError(f"mesh {items}: sizes must be positive, with at most one -1 (fill)")
    known = math.prod(s for s in sizes if s != -1)
    if fills:
        if n % known:
            raise ValueError(f"mesh {items}: {n} devices are not divisible by the fixed axis sizes (product {known})")
        sizes[fills[0]] = n // known
    if math.prod(sizes) != n:
        raise ValueError(
            f"mesh {items}: axis sizes multiply to {math.prod(sizes)} but there are {n} devices; "
            f"use -1 for one axis to fill"
        )
    dev = np.asarray(devices, dtype=object).reshape(sizes)
    return Mesh(dev, tuple(names), axis_types=(AxisType.Auto,) * len(names))


def parse_mesh_arg(text: str) -> list[tuple[str, int]]:
    """`"data=2,fsdp=4"` → `[("data", 2), ("fsdp", 4)]` (CLI helper)."""
    out = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        if "=" not in part:
            raise ValueError(f"--mesh {text!r}: expected name=size pairs like data=2,fsdp=4, got {part!r}")
        k, v = part.split("=", 1)
        out.append((k.strip(), int(v)))
    return out


def mesh_size(axes: Sequence[Sequence[Any]]) -> int | None:
    """Product of the sizes, or None when one axis is -1."""
    sizes = [int(s) for _, s in axes]
    return None if -1 in sizes else math.prod(sizes)


def _rule_table(rules: Iterable[Sequence[Any]]) -> dict[str, tuple[str, ...]]:
    table = {}
    for name, axes in rules:
        if axes is None:
            table[name] = ()
        elif isinstance(axes, str):
            table[name] = (axes,)
        else:
            table[name] = tuple(axes)
    return table


def logical_to_mesh(
    logical: Sequence[str | None], shape: Sequence[int], mesh: Mesh, rules, *, min_bytes: int = 0, itemsize: int = 4
) -> P:
    """One tensor's logical names → a PartitionSpec over `mesh`.

    Mesh axes missing from the mesh or of size 1 are dropped; a mesh axis is used at most once (first dim wins);
    a dim whose size is not divisible by its axes' product stays unsharded; tensors below `min_bytes` replicate.
    """
    if len(logical) != len(shape):
        raise ValueError(f"logical axes {tuple(logical)} do not match shape {tuple(shape)}")
    if math.prod(shape) * itemsize < min_bytes:
        return P()
    table = _rule_table(rules)
    used: set[str] = set()
    spec = []
    for name, dim in zip(logical, shape):
        if name is not None and name not in table:
            raise ValueError(
                f"logical axis {name!r} has no sharding rule; rules cover {sorted(table)} "
                f"(add ({name!r}, None) to sharding_rules to replicate it)"
            )
        axes = [a for a in table.get(name, ()) if a in mesh.shape and mesh.shape[a] > 1 and a not in used]
        size = math.prod(mesh.shape[a] for a in axes)
        if not axes or dim % size:
            spec.append(None)
            continue
        used.update(axes)
        spec.append(tuple(axes) if len(axes) > 1 else axes[0])
    while spec and spec[-1] is None:
        spec.pop()
    return P(*spec)


def logical_specs(state: nnx.State | Any) -> Any:
    """Pure nested dict of the logical PartitionSpecs of an (abstract) `nnx.State` of params."""
    specs = nnx.get_partition_spec(state)
    if isinstance(specs, nnx.State):
        return specs.to_pure_dict()
    return specs


def _is_spec(x) -> bool:
    return isinstance(x, P)


def param_shardings(
    specs: Any,
    shapes: Any,
    mesh: Mesh,
    rules,
    *,
    min_bytes: int = DEFAULT_MIN_BYTES,
    replicate: Sequence[str] = DEFAULT_REPLICATE,
) -> Any:
    """NamedSharding tree for params, from trees of logical specs and of shapes/ShapeDtypeStructs.

    Params whose path matches a regex in `replicate` are replicated whatever their logical names say.
    """
    pats = [re.compile(r) for r in replicate]

    def one(path, spec, x):
        if any(p.search(pytree.path_str(path)) for p in pats):
            return NamedSharding(mesh, P())
        itemsize = np.dtype(getattr(x, "dtype", np.float32)).itemsize
        return NamedSharding(
            mesh, logical_to_mesh(tuple(spec), tuple(x.shape), mesh, rules, min_bytes=min_bytes, itemsize=itemsize)
        )

    return jax.tree_util.tree_map_with_path(one, specs, shapes, is_leaf=_is_spec)


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def batch_sharding(mesh: Mesh, rules) -> NamedSharding:
    """Leading (batch) dim over the mesh axes of the "batch" rule."""
    axes = tuple(a for a in _rule_table(rules).get("batch", ()) if a in mesh.shape)
    return NamedSharding(mesh, P(axes if len(axes) != 1 else axes[0]) if axes else P())


def check_batch_size(batch_size: int, mesh: Mesh, rules, *, what: str = "batch_size") -> None:
    """The global batch must split evenly over the batch mesh axes."""
    spec = batch_sharding(mesh, rules).spec
    axes = spec[0] if spec else ()
    axes = (axes,) if isinstance(axes, str) else tuple(axes or ())
    n = math.prod(mesh.shape[a] for a in axes)
    if batch_size % n:
        raise ValueError(
            f"{what}={batch_size} is not divisible by the {n} batch shards (mesh axes {axes} of "
            f"{dict(mesh.shape)}); choose a multiple of {n}"
        )


def tree_paths(tree: Any) -> dict[str, Any]:
    """`{"a.b.c": leaf}` for a pytree whose leaves may be shardings (`pytree.tree_paths`)."""
    return pytree.tree_paths(tree, is_leaf=_is_sharding)


def _is_sharding(x) -> bool:
    return isinstance(x, jax.sharding.Sharding)


def derived_shardings(tree_abstract: Any, params_shardings: Any, mesh: Mesh) -> Any:
    """Shardings for a tree derived from the params (optimizer moments, LoRA factors): a leaf whose path ends
    with a param's path and has the param's shape gets that param's sharding; other leaves are replicated.

    This avoids `jax.jit(tx.init)` on an Auto mesh, which would give replicated Adam moments.
    """
    by_path = {}
    for p, s in jax.tree_util.tree_flatten_with_path(params_shardings, is_leaf=_is_sharding)[0]:
        by_path[pytree.path_keys(p)] = s
    rep = replicated(mesh)

    def one(path, x):
        keys = pytree.path_keys(path)
        for i in range(len(keys)):
            s = by_path.get(keys[i:])
            if s is not None:
                return s if len(s.spec) <= len(x.shape) else rep
        return rep

    return jax.tree_util.tree_map_with_path(one, tree_abstract)


def report(shapes: Any, shardings: Any, *, min_bytes: int = REPORT_MIN_BYTES) -> list[str]:
    """One line per parameter over `min_bytes`: path, shape, spec, per-device size."""
    lines = []
    flat_s = tree_paths(shardings)
    for name, x in tree_paths(shapes).items():
        nbytes = math.prod(x.shape) * np.dtype(x.dtype).itemsize
        if nbytes < min_bytes:
            continue
        s = flat_s[name]
        shard = s.shard_shape(tuple(x.shape))
        per_dev = math.prod(shard) * np.dtype(x.dtype).itemsize
        lines.append(
            f"  {name:60s} {tuple(x.shape)!s:22s} {tuple(s.spec)!s:34s} "
            f"{nbytes / 2**20:8.2f} MiB → {per_dev / 2**20:8.2f} MiB/device"
        )
    return lines


def bytes_per_device(shapes: Any, shardings: Any) -> int:
    """Bytes one device holds for a tree of arrays laid out by `shardings`."""
    total = 0
    for x, s in zip(jax.tree.leaves(shapes), jax.tree.leaves(shardings, is_leaf=_is_sharding)):
        total += math.prod(s.shard_shape(tuple(x.shape))) * np.dtype(x.dtype).itemsize
    return total
