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

* ``WORKDIR/config.json``: the task's config (written atomically; a resume must match its
  ``kind`` and ``model``);
* ``WORKDIR/checkpoints/<step>/state``: orbax ``CheckpointManager`` saves of the TrainState
  every ``ckpt_every`` steps, at the end and on KeyboardInterrupt;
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

import json
import math
import os
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from jaxcomp._io import atomic_write_bytes, write_json
from jaxcomp._progress import tqdm
from jaxcomp.checkpoint import CHECKPOINTS_NAME, CONFIG_NAME, STATE_ITEM
from jaxcomp.errors import CheckpointError, ConfigError, JaxcompError

METRICS_NAME = "metrics.jsonl"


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


def _check_config(workdir: Path, config: dict) -> None:
    path = workdir / CONFIG_NAME
    if not path.exists():
        return
    try:
        old = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path}: invalid JSON ({e})") from None
    for key in ("kind", "model"):
        if key in config and old.get(key) != json.loads(json.dumps(config[key])):
            raise CheckpointError(
                f"{path}: the workdir holds a different {key} than this run; "
                "use a new --out or the same model"
            )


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

    Returns:
        (final state, list of the metrics rows logged by this call).

    Raises:
        NonFiniteLossError: naming the step whose loss was not finite.
    """

    for name, v in (("steps", steps), ("ckpt_every", ckpt_every), ("log_every", log_every),
                    ("max_to_keep", max_to_keep)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise ConfigError(f"fit: {name} must be an integer >= 1, got {v}")
    workdir = Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    _check_config(workdir, config)
    lead = jax.process_index() == 0
    if lead:
        write_json(workdir / CONFIG_NAME, config)
    mesh = mesh or data_mesh()
    rep = NamedSharding(mesh, P())

    with_model_state = init_model_state is not None
    state = replicate(create_train_state(init_params, tx, init_model_state), mesh)
    state, mgr = _restore_latest(workdir, state, max_to_keep)
    start = int(jax.device_get(state.step))
    if lead:
        _truncate_metrics(workdir / METRICS_NAME, start)

    step_fn = jax.jit(
        make_train_step(loss_fn, tx, with_model_state),
        donate_argnums=(0,),
        out_shardings=(jax.tree.map(lambda _: rep, state), rep),
    )
    key = jax.random.key(seed)
    rows: list[dict] = []
    last_saved = start if mgr.latest_step() is not None else None

    def save(st: TrainState) -> None:
        nonlocal last_saved
        s = int(jax.device_get(st.step))
        if s == last_saved:
            return
        mgr.save(
            s, args=ocp.args.Composite(**{STATE_ITEM: ocp.args.StandardSave(_state_dict(st))}),
            force=True,
        )
        last_saved = s

    metrics_file = open(workdir / METRICS_NAME, "a") if lead else None  # noqa: SIM115
    bar = tqdm(total=steps, initial=start, desc=desc, disable=not (progress and lead))
    t_last, last_logged = time.perf_counter(), start
    try:
        for step in range(start, steps):
            batch = shard_batch(get_batch(step), mesh)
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
    except KeyboardInterrupt:
        # Keep what was trained: the state after the last finished step (unless donated away
        # by a step that was interrupted mid-call).
        if not any(x.is_deleted() for x in jax.tree.leaves(state) if hasattr(x, "is_deleted")):
            save(state)
        raise
    finally:
        bar.close()
        mgr.wait_until_finished()
        mgr.close()
        if metrics_file is not None:
            metrics_file.close()
    return state, rows
