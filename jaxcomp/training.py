"""The shared training loop: jitted step, data-parallel sharding, orbax checkpoints, resume, logs.

Used by the depth finetuning (``jaxcomp train depth``) and meant for the inpainter and the
mu/eta learning. A task supplies

* ``loss_fn(params, batch, rng) -> (loss, metrics)``, pure and jit-able (or the model-state
  form below);
* an optax ``GradientTransformation``;
* ``get_batch(step) -> dict of numpy arrays`` (leading axis = global batch), a pure function of
  the step so that a resumed run sees the same data as an uninterrupted one.

``fit`` then runs ``train_step`` (one jit, state donated) from the workdir's latest checkpoint
(or ``init_params``) to ``steps``:

* ``WORKDIR/config.json``: the task's config (written atomically) and its ``history``;
  a resume must match it (:func:`check_resume`, "Resuming" below);
* ``WORKDIR/checkpoints/<step>/state``: orbax ``CheckpointManager`` saves of the TrainState
  every ``ckpt_every`` steps, at the end and on an interrupt (Ctrl-C, SIGTERM: the state of the
  last finished step; see "Interrupts" below);
* ``WORKDIR/metrics.jsonl``: one JSON line per ``log_every`` steps; a tqdm bar shows the loss;
* a non-finite loss stops the run (``NonFiniteLossError`` naming the step) without saving the
  bad state, so the last good checkpoint stays the latest;
* on resume, metrics rows logged after the restored step (a run killed between a log and the
  next checkpoint) are dropped, so each step is logged once; an unreadable latest checkpoint
  is moved to ``WORKDIR/corrupt/<step>`` with a warning and the previous one is used.

Model state (the one mechanism for state that is not trained by gradients, e.g. BatchNorm's
running statistics): pass ``fit(..., init_model_state=TREE)`` and the loss function becomes
``loss_fn(params, model_state, batch, rng) -> (loss, (metrics, new_model_state))``; the new
state (same structure) replaces the old one after each step. It lives in
``TrainState.model_state``, is replicated like the parameters (so a BatchNorm over the sharded
batch computes global statistics: XLA all-reduces the means), and is saved in the checkpoint
as ``model_state`` beside ``params`` and restored on resume. Without ``init_model_state``,
``model_state`` is ``{}``, the loss function keeps its 3-argument form and checkpoints hold
exactly {"step", "params", "opt_state"}, as before.

Resuming: a workdir that holds a checkpoint resumes only a run of the same settings. The
whole config the task passes (``kind``, ``model``, the ``train`` settings, ``data_sha256``,
the content of every sequence (:func:`data_digests`), ...) is compared with ``config.json``
key by key; a difference in any key outside :data:`RESUME_MAY_DIFFER` is refused in one line
naming the differing fields (start again with ``--force-new``, :func:`start_afresh`, or a
fresh ``--out``). The keys that may differ (a larger ``steps``, ``ckpt_every``, ``log_every``,
the device count, and the data's paths when their content is the same) are recorded in
``config.json``'s ``history``: one entry per start, resume and interrupt, with the time, the
command line, the step and each changed field as ``[old, new]``. A ``steps`` below the step
already reached is refused. A key that only one side records (a workdir written before it
existed) is not compared. A finished run re-invoked with the same settings trains no step and
leaves ``config.json`` as it is.

Interrupts (:mod:`jaxcomp.interrupts`): the loop reports ``compile`` before its first step
and is a safe point (``work``) after each finished step, so that a signal lands between steps
with the state of the last one alive (not donated to a step in flight); that state is saved
unless it is on disk already (never the same step twice), the pending writes are waited for
and the interrupt goes on up (exit 130). A save runs in :func:`jaxcomp.interrupts.deferred`:
a signal during it (point ``checkpoint``) lets it finish and then stops the run.

Data parallelism: ``jax.make_mesh((n,), ("data",))`` over all devices, the batch sharded
``NamedSharding(mesh, P("data"))``, parameters and optimizer state replicated (``P()``); XLA
inserts the gradient all-reduce.

Multi-host: start one process per host with the same command and
``JAX_COORDINATOR_ADDRESS=host0:1234 JAX_NUM_PROCESSES=<hosts> JAX_PROCESS_ID=<rank>`` in the
environment (or under SLURM / Open MPI, where ``jax.distributed.initialize()`` detects them);
``maybe_initialize_distributed`` calls ``jax.distributed.initialize()`` when they are set. Each
process then loads its slice of the global batch (``get_batch`` returns the process-local rows
when ``jax.process_count() > 1``: rows ``process_index::process_count`` of the step's batch is
the usual choice) and only process 0 writes logs; orbax coordinates the checkpoint writes. The
workdir must be on a filesystem all hosts share.
"""

from __future__ import annotations

import contextlib
import datetime
import hashlib
import json
import math
import os
import re
import shutil
import sys
import time
from collections.abc import Callable, Collection, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from jaxcomp import interrupts
from jaxcomp._io import atomic_write_bytes, jsonable, write_json
from jaxcomp._progress import tqdm
from jaxcomp.checkpoint import CHECKPOINTS_NAME, CONFIG_NAME, STATE_ITEM, latest_step
from jaxcomp.errors import CheckpointError, ConfigError, JaxcompError

METRICS_NAME = "metrics.jsonl"
CORRUPT_NAME = "corrupt"
HISTORY_KEY = "history"
# The config keys (dotted paths into config.json) a resumed run may change: they do not change
# what the steps compute, or (steps) only how many there are. "train.data", the sequences'
# paths, only while "data_sha256" (their content) is recorded on both sides and equal.
RESUME_MAY_DIFFER = ("train.steps", "train.ckpt_every", "train.log_every", "train.devices",
                     "train.data")
DATA_KEY = "data_sha256"


class NonFiniteLossError(JaxcompError):
    """The loss became NaN/inf; the run stopped and kept its last good checkpoint."""


class TrainState(NamedTuple):
    """Plain-pytree training state.

    Attributes:
        step: int32 scalar, number of optimizer steps taken.
        params: parameter pytree.
        opt_state: optax state for ``params``.
        model_state: state the loss function updates but gradients do not (e.g. BatchNorm
            statistics, ``{"batch_stats": ...}``); ``{}`` when the task has none.
    """

    step: jax.Array
    params: Any
    opt_state: Any
    model_state: Any = {}  # shared but never mutated: each step returns a new state


def create_train_state(params, tx: optax.GradientTransformation,
                       model_state=None) -> TrainState:
    """A step-0 TrainState for ``params`` (float arrays), optimizer ``tx`` and optional
    ``model_state`` (None: ``{}``)."""
    params = jax.tree.map(jnp.asarray, params)
    model_state = {} if model_state is None else jax.tree.map(jnp.asarray, model_state)
    return TrainState(jnp.zeros((), jnp.int32), params, tx.init(params), model_state)


def make_train_step(
    loss_fn: Callable,
    tx: optax.GradientTransformation,
    with_model_state: bool = False,
):
    """Builds ``train_step(state, batch, rng) -> (state, metrics)`` (not yet jitted).

    Args:
        loss_fn: ``(params, batch, rng) -> (scalar loss, dict of scalar metrics)``; with
            ``with_model_state``, ``(params, model_state, batch, rng) -> (scalar loss,
            (metrics, new model_state))``.
        tx: the optimizer.
        with_model_state: the loss function takes and returns ``state.model_state``.

    Returns:
        The step function; metrics gain "loss" and "grad_norm".
    """

    def train_step(state: TrainState, batch, rng):
        if with_model_state:
            (loss, (metrics, model_state)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
                state.params, state.model_state, batch, rng
            )
        else:
            (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(
                state.params, batch, rng
            )
            model_state = state.model_state
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {**metrics, "loss": loss, "grad_norm": optax.global_norm(grads)}
        return TrainState(state.step + 1, params, opt_state, model_state), metrics

    return train_step


def maybe_initialize_distributed() -> bool:
    """Calls ``jax.distributed.initialize()`` when multi-host environment variables are set.

    Returns:
        True if initialised (JAX_COORDINATOR_ADDRESS, or SLURM/Open MPI with several tasks).
    """
    multi = "JAX_COORDINATOR_ADDRESS" in os.environ
    multi |= int(os.environ.get("SLURM_NTASKS", "1")) > 1
    multi |= int(os.environ.get("OMPI_COMM_WORLD_SIZE", "1")) > 1
    if multi:
        jax.distributed.initialize()
    return multi


def data_mesh(devices=None) -> jax.sharding.Mesh:
    """A 1-D ("data",) mesh over ``devices`` (default: all devices of all processes).

    The axis is ``AxisType.Auto`` (GSPMD propagation): jax >= 0.7 makes ``make_mesh`` axes
    Explicit by default, which would make every op of the model spell out its sharding.
    """
    devices = list(devices) if devices is not None else jax.devices()
    return jax.make_mesh(
        (len(devices),), ("data",), axis_types=(jax.sharding.AxisType.Auto,), devices=devices
    )


def shard_batch(batch, mesh: jax.sharding.Mesh):
    """Places a (process-local) numpy batch on the mesh, split along axis 0 over "data".

    Raises:
        JaxcompError: the global batch does not divide by the number of devices.
    """
    sharding = NamedSharding(mesh, P("data"))
    n = mesh.devices.size

    def put(x):
        x = np.asarray(x)
        global_rows = x.shape[0] * jax.process_count()
        if global_rows % n:
            raise JaxcompError(f"batch size {global_rows} does not divide over {n} devices")
        return jax.make_array_from_process_local_data(sharding, x)

    return jax.tree.map(put, batch)


def replicate(tree, mesh: jax.sharding.Mesh):
    """Replicates a pytree on every device of ``mesh`` (fresh buffers: safe to donate)."""
    return jax.device_put(tree, NamedSharding(mesh, P()), may_alias=False)


def _state_dict(state: TrainState) -> dict:
    d = {"step": state.step, "params": state.params, "opt_state": state.opt_state}
    # Saved only when there is some, so that checkpoints without model state stay the same
    # tree as before it existed (and old workdirs resume).
    if jax.tree.leaves(state.model_state):
        d["model_state"] = state.model_state
    return d


def sequence_digest(path: str | os.PathLike) -> str:
    """The sha256 of what a sequence's training reads: ``sequence.json``, ``frames.csv`` (the
    timestamps, poses, per-frame commands and image names), ``commands.csv`` if present, and
    the bytes of every colour and depth image frames.csv names, in its order.

    Reading is the cost (about a second per GB from the page cache); the tasks decode the same
    files afterwards anyway. Files the sequence does not use (previews, notes) are not read.

    Raises:
        SequenceError: the folder is not a readable sequence (as :func:`load_sequence`).
    """
    # local: start-up time (the command line parses without the data modules)
    from jaxcomp.data import load_sequence

    seq = load_sequence(path)  # validated: a bad sequence gets the loaders' own message
    h = hashlib.sha256()

    def add(label: str, p: Path | None) -> None:
        h.update(f"{label}\0".encode())
        if p is None:
            return
        with open(p, "rb") as f:
            while chunk := f.read(1 << 20):
                h.update(chunk)
        h.update(b"\0")

    root = Path(path)
    add("sequence.json", root / "sequence.json")
    add("frames.csv", root / "frames.csv")
    add("commands.csv", root / "commands.csv" if (root / "commands.csv").is_file() else None)
    for i in range(len(seq)):
        add(f"rgb {i}", seq.rgb_path(i))
        add(f"depth {i}", seq.depth_path(i))
    return h.hexdigest()


def data_digests(paths: Sequence[str | os.PathLike]) -> list[str]:
    """:func:`sequence_digest` of each sequence folder, in the given order (the order is part
    of the run: it decides the batches). Recorded as config.json's ``data_sha256``."""
    return [sequence_digest(p) for p in paths]


def _read_workdir_config(workdir: Path) -> dict | None:
    path = workdir / CONFIG_NAME
    if not path.exists():
        return None
    try:
        old = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path}: invalid JSON ({e})") from None
    except OSError as e:
        raise CheckpointError(f"{path}: cannot read ({e.strerror or e})") from None
    if not isinstance(old, dict):
        raise CheckpointError(f"{path}: not a JSON object")
    return old


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _field_name(key: str) -> str:
    if key == DATA_KEY:
        return "data (the sequences' content)"
    return key.removeprefix("train.")


def _short(v: Any) -> str:
    text = json.dumps(v)
    return text if len(text) <= 40 else text[:37] + "..."


def check_resume(workdir: str | os.PathLike, config: dict, *,
                 may_differ: Collection[str] = RESUME_MAY_DIFFER,
                 ignore: Collection[str] = (),
                 aliases: Mapping[str, Mapping] | None = None) -> dict[str, list] | None:
    """Compares a run's config with the one of the workdir it would resume.

    Every key (dotted path: ``train.lr``, ``model.groups``) present on both sides is compared;
    a key only one side records is not (a workdir written before the key existed). Tasks call
    this early, with the part of the config they know before loading their data, to refuse
    before any heavy work; :func:`fit` calls it again with the whole config.

    Args:
        workdir: the run directory.
        config: the run's config (JSON-able; may be partial).
        may_differ: keys that may change on resume (:data:`RESUME_MAY_DIFFER`).
        ignore: keys not compared at all (what the task itself updates after training, such
            as a learned value).
        aliases: ``{key: {old spelling: new spelling}}``: values an earlier version wrote
            for what is now spelled otherwise (``train.attitude``: "target" is "recorded"),
            read as their new spelling before the comparison.

    Returns:
        None when the workdir holds no run to resume (no config.json or no checkpoint yet),
        else the changed keys allowed to differ, ``{key: [old, new]}``.

    Raises:
        CheckpointError: one line naming the differing fields, and how to start again.
    """
    workdir = Path(workdir)
    old = _read_workdir_config(workdir)
    if old is None or latest_step(workdir) is None:
        return None
    flat_old = _flatten({k: v for k, v in old.items() if k != HISTORY_KEY})
    for key, spelling in (aliases or {}).items():
        v = flat_old.get(key)
        if isinstance(v, str | int | float | bool) and v in spelling:
            flat_old[key] = spelling[v]
    flat_new = _flatten({k: v for k, v in jsonable(config).items() if k != HISTORY_KEY})
    allowed = set(may_differ)
    if DATA_KEY not in flat_old or DATA_KEY not in flat_new:
        allowed.discard("train.data")  # the paths are all there is to compare
    refused, changed = [], {}
    for key in flat_new:
        if key not in flat_old or key in ignore or flat_old[key] == flat_new[key]:
            continue
        if key in allowed:
            changed[key] = [flat_old[key], flat_new[key]]
        else:
            refused.append(key)
    if refused:
        shown = []
        for k in refused:
            if k == DATA_KEY and "train.data" in changed:  # other sequences: show the paths
                old_paths, new_paths = changed.pop("train.data")
                gone = [x for x in old_paths if x not in new_paths] or ["..."]
                added = [x for x in new_paths if x not in old_paths] or ["..."]
                shown.append(f"data ({' '.join(gone)} -> {' '.join(added)})")
            elif k == DATA_KEY:
                shown.append("data (the sequences' content changed)")
            else:
                shown.append(f"{_field_name(k)} ({_short(flat_old[k])} -> {_short(flat_new[k])})")
        raise CheckpointError(
            f"{workdir}: holds a run with other settings: {', '.join(shown)}; resume it with "
            "its own settings, or start again with --force-new or a fresh --out")
    return changed


def start_afresh(workdir: str | os.PathLike, outputs: Sequence[str] = ()) -> bool:
    """Removes a workdir's previous run (``--force-new``): config.json, checkpoints/,
    metrics.jsonl, corrupt/ and the task's ``outputs`` (names inside the workdir). Other files
    are left alone. Runs as one uninterruptible block.

    Returns:
        Whether there was a run to remove (then a line says so on stderr).
    """
    workdir = Path(workdir)
    names = (CONFIG_NAME, CHECKPOINTS_NAME, METRICS_NAME, CORRUPT_NAME, *outputs)
    present = [workdir / n for n in names if (workdir / n).exists() or (workdir / n).is_symlink()]
    if not present:
        return False
    step = latest_step(workdir)
    with interrupts.deferred():
        for p in present:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
    at = "" if step is None else f" (at step {step})"
    print(f"--force-new: removed the previous run in {workdir}{at}; starting afresh",
          file=sys.stderr)
    return True


def _history_entry(event: str, step: int, argv: Sequence[str] | None,
                   changed: dict | None = None) -> dict:
    entry = {"time": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
             "event": event, "step": int(step),
             "argv": list(sys.argv if argv is None else argv)}
    if changed:
        entry["changed"] = {_field_name(k): v for k, v in changed.items()}
    return entry


def _append_history(workdir: Path, entry: dict) -> None:
    """Adds an entry to config.json's history (best effort: the run's outcome stands)."""
    try:
        cfg = _read_workdir_config(workdir)
        if cfg is None:
            return
        cfg[HISTORY_KEY] = [*cfg.get(HISTORY_KEY, []), entry]
        write_json(workdir / CONFIG_NAME, cfg)
    except (OSError, JaxcompError) as e:
        print(f"warning: {workdir / CONFIG_NAME}: history not updated ({e})", file=sys.stderr)


def _manager(workdir: Path, max_to_keep: int):
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
    return ocp.CheckpointManager(workdir / CHECKPOINTS_NAME, options=options)


def _restore_latest(workdir: Path, state: TrainState, max_to_keep: int):
    """The newest readable checkpoint's state (else ``state``) and the checkpoint manager.

    A checkpoint that cannot be read (a disk filled up, a copy cut short) is moved to
    ``WORKDIR/corrupt/<step>`` with a warning, and the previous one is tried, so that a run
    resumes from its last good state instead of stopping; the moved folder is kept for
    inspection.

    Raises:
      CheckpointError: no checkpoint is readable although some exist.
    """

    abstract = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), _state_dict(state))
    mgr = _manager(workdir, max_to_keep)
    tried = []
    while (step := mgr.latest_step()) is not None:
        try:
            restored = mgr.restore(step, args=ocp.args.Composite(
                **{STATE_ITEM: ocp.args.StandardRestore(abstract)}))[STATE_ITEM]
        except Exception as e:  # orbax raises many types for a damaged tree; each is reported
            if jax.process_index() != 0:
                raise CheckpointError(f"{workdir / CHECKPOINTS_NAME / str(step)}: cannot "
                                      f"resume ({type(e).__name__})") from e
            mgr.close()
            bad = workdir / CHECKPOINTS_NAME / str(step)
            dest = workdir / "corrupt" / str(step)
            dest.parent.mkdir(exist_ok=True)
            shutil.rmtree(dest, ignore_errors=True)
            os.replace(bad, dest)
            tried.append(step)
            print(f"warning: {bad}: unreadable checkpoint ({type(e).__name__}: "
                  f"{str(e).splitlines()[0][:120] if str(e) else ''}); moved to {dest}, "
                  "trying the previous one", file=sys.stderr)
            mgr = _manager(workdir, max_to_keep)
            continue
        return TrainState(restored["step"], restored["params"], restored["opt_state"],
                          restored.get("model_state", state.model_state)), mgr
    if tried:
        raise CheckpointError(f"{workdir / CHECKPOINTS_NAME}: no readable checkpoint (steps "
                              f"{', '.join(map(str, tried))} were damaged; moved to "
                              f"{workdir / 'corrupt'}); remove the workdir to start afresh")
    return state, mgr


def _truncate_metrics(path: Path, step: int) -> None:
    """Drops the metrics rows logged after ``step`` (the restored step), so that a run killed
    after its last checkpoint does not log those steps twice when it resumes."""
    if not path.exists():
        return
    keep, dropped = [], 0
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:  # a line cut short by the kill
            dropped += 1
            continue
        if isinstance(row, dict) and row.get("step", 0) <= step:
            keep.append(line)
        else:
            dropped += 1
    if dropped:
        atomic_write_bytes(path, "".join(f"{x}\n" for x in keep).encode())


def fit(
    workdir: str | os.PathLike,
    *,
    init_params,
    tx: optax.GradientTransformation,
    loss_fn: Callable,
    get_batch: Callable[[int], Any],
    steps: int,
    config: dict,
    ckpt_every: int = 500,
    log_every: int = 10,
    max_to_keep: int = 3,
    seed: int = 0,
    mesh: jax.sharding.Mesh | None = None,
    progress: bool = True,
    desc: str = "train",
    init_model_state=None,
    resume_ignore: Collection[str] = (),
    resume_aliases: Mapping[str, Mapping] | None = None,
    argv: Sequence[str] | None = None,
) -> tuple[TrainState, list[dict]]:
    """Trains to ``steps``, resuming from the workdir's latest checkpoint.

    Args:
        workdir: run directory (created).
        init_params: starting parameters for a fresh run (also the restore template).
        tx: optimizer.
        loss_fn: ``(params, batch, rng) -> (loss, metrics)``; with ``init_model_state``,
            ``(params, model_state, batch, rng) -> (loss, (metrics, new_model_state))``.
        get_batch: ``step -> batch`` (numpy pytree, leading axis = batch).
        steps: total number of optimizer steps of the run.
        config: JSON-able run config (``kind``, ``model``, ...) saved as ``config.json``.
        ckpt_every: checkpoint period in steps.
        log_every: metrics period in steps.
        max_to_keep: checkpoints kept.
        seed: base PRNG seed; step ``s`` uses ``fold_in(key(seed), s)``.
        mesh: data mesh (default ``data_mesh()``).
        progress: show a tqdm bar.
        desc: bar label.
        init_model_state: starting model state for a fresh run (also the restore template),
            e.g. ``{"batch_stats": ...}``; None: the task has none (see the module docstring).
        resume_ignore: config keys not compared on resume (:func:`check_resume`).
        resume_aliases: earlier spellings of config values (:func:`check_resume`).
        argv: the command line for config.json's history (default ``sys.argv``).

    Returns:
        (final state, list of the metrics rows logged by this call).

    Raises:
        NonFiniteLossError: naming the step whose loss was not finite.
        CheckpointError: the workdir holds a run of other settings (:func:`check_resume`), or
            one already past ``steps``.
        KeyboardInterrupt: (:class:`jaxcomp.interrupts.Interrupted` at a safe point) after
            the state of the last finished step was saved.
    """

    for name, v in (("steps", steps), ("ckpt_every", ckpt_every), ("log_every", log_every),
                    ("max_to_keep", max_to_keep)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise ConfigError(f"fit: {name} must be an integer >= 1, got {v}")
    workdir = Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    changed = check_resume(workdir, config, ignore=resume_ignore, aliases=resume_aliases)
    lead = jax.process_index() == 0
    mesh = mesh or data_mesh()
    rep = NamedSharding(mesh, P())

    with_model_state = init_model_state is not None
    state = replicate(create_train_state(init_params, tx, init_model_state), mesh)
    state, mgr = _restore_latest(workdir, state, max_to_keep)
    start = int(jax.device_get(state.step))
    resumed = mgr.latest_step() is not None
    if resumed and start > steps:
        mgr.close()
        raise CheckpointError(f"{workdir}: the run is at step {start}, past --steps {steps}; "
                              f"give --steps {start} or more, or start again with --force-new "
                              "or a fresh --out")
    if lead:
        # A finished run asked again with the same settings trains nothing: its config.json
        # (and its provenance) stays as it is.
        if not resumed or changed or start < steps:
            old = _read_workdir_config(workdir) if resumed else None
            history = list(old.get(HISTORY_KEY, [])) if old else []
            history.append(_history_entry("resume" if resumed else "start", start, argv,
                                          changed))
            write_json(workdir / CONFIG_NAME, {**config, HISTORY_KEY: history})
        _truncate_metrics(workdir / METRICS_NAME, start)

    step_fn = jax.jit(
        make_train_step(loss_fn, tx, with_model_state),
        donate_argnums=(0,),
        out_shardings=(jax.tree.map(lambda _: rep, state), rep),
    )
    key = jax.random.key(seed)
    rows: list[dict] = []
    last_saved = start if resumed else None

    def save(st: TrainState) -> None:
        # Never the same step twice (orbax refuses it: StepAlreadyExistsError), and never cut:
        # a signal during the save lets it finish, then stops the run (deferred).
        nonlocal last_saved
        s = int(jax.device_get(st.step))
        if s == last_saved or (s == start and not resumed) or s in mgr.all_steps():
            return
        with interrupts.deferred(), _writing_checkpoint(workdir, s):
            interrupts.point("checkpoint")
            mgr.save(
                s, args=ocp.args.Composite(
                    **{STATE_ITEM: ocp.args.StandardSave(_state_dict(st))}),
                force=True,
            )
            last_saved = s

    def wait() -> None:
        with _writing_checkpoint(workdir, last_saved):
            mgr.wait_until_finished()

    metrics_file = open(workdir / METRICS_NAME, "a") if lead else None  # noqa: SIM115
    bar = tqdm(total=steps, initial=start, desc=desc, disable=not (progress and lead),
               safe_point=False)  # the loop's own safe point comes after the step's log row
    t_last, last_logged = time.perf_counter(), start
    try:
        for step in range(start, steps):
            batch = shard_batch(get_batch(step), mesh)
            if step == start:
                interrupts.point("compile")
            new_state, metrics = step_fn(state, batch, jax.random.fold_in(key, step))
            state = new_state
            loss = float(jax.device_get(metrics["loss"]))
            if not math.isfinite(loss):
                raise NonFiniteLossError(
                    f"{workdir}: loss is {loss} at step {step + 1}; stopped, the last good "
                    f"checkpoint (step {last_saved}) is kept"
                )
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.4f}")
            done = step + 1
            if done % log_every == 0 or done == steps:
                now = time.perf_counter()
                row = {"step": done, "time": time.time()}
                row.update({k: float(v) for k, v in jax.device_get(metrics).items()})
                row["steps_per_s"] = (done - last_logged) / max(now - t_last, 1e-9)
                t_last, last_logged = now, done
                rows.append(row)
                if metrics_file is not None:
                    metrics_file.write(json.dumps(row) + "\n")
                    metrics_file.flush()
            if done % ckpt_every == 0 or done == steps:
                save(state)
            interrupts.checkpoint("work")  # between steps: ``state`` is alive, not donated
    except KeyboardInterrupt:
        # Keep what was trained: the state after the last finished step. With the console
        # script's handlers the interrupt comes at a safe point, where the state is alive;
        # without them (library use) a KeyboardInterrupt inside a step may have donated it.
        if not any(x.is_deleted() for x in jax.tree.leaves(state) if hasattr(x, "is_deleted")):
            save(state)
        if lead:
            wait()
            _append_history(workdir, _history_entry(
                "interrupted", last_saved if last_saved is not None else start, argv))
        raise
    finally:
        bar.close()
        try:
            wait()
        finally:
            mgr.close()
            if metrics_file is not None:
                metrics_file.close()
    return state, rows


@contextlib.contextmanager
def _writing_checkpoint(workdir: Path, step: int | None):
    """Turns a checkpoint write that fails (a full disk, a quota) into one line, and removes
    what orbax left of it (its ``*.orbax-checkpoint-tmp*`` folders): the previous checkpoint
    stays the latest.

    Orbax reports a failed write as whatever its storage raised: an ``OSError``, or
    tensorstore's ``ValueError`` ("Failed to write ... [os_error_code='28']").

    Raises:
      CheckpointError: naming the checkpoint and the reason.
    """
    try:
        yield
    except (OSError, ValueError) as e:
        text = str(e)
        code = re.search(r"os_error_code='?(\d+)", text)
        if isinstance(e, OSError) and e.strerror:
            reason = e.strerror
        elif code:
            reason = os.strerror(int(code.group(1)))
        elif isinstance(e, ValueError) and "writ" not in text.lower():
            raise  # not a write: a bug, with its traceback
        else:
            reason = text.splitlines()[0][:200] if text else type(e).__name__
        folder = workdir / CHECKPOINTS_NAME
        for left in folder.glob("*.orbax-checkpoint-tmp*"):
            shutil.rmtree(left, ignore_errors=True)
        # Orbax writes in the background: the step that failed may be an earlier one than
        # ``step``, the latest asked for.
        raise CheckpointError(f"{folder}: cannot write a checkpoint (step {step} or before: "
                              f"{reason}); the complete ones there are kept") from None
