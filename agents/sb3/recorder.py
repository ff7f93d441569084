"""The recorder's logic, :class:`Recording`; :class:`agents.sb3.RecordRun` is it as an SB3
``BaseCallback``."""

from __future__ import annotations

import contextlib
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agents.core.recorders import Flusher, write_batch
from agents.core.text import printable
from agents.sb3.common import (
    AUTO_MAX_PARAMETERS,
    CHECKPOINT_EVERY,
    EVALUATION_EVERY,
    FLUSH_BYTES,
    FLUSH_EVERY,
    HYPERPARAMETERS,
    PROBE_POINTS,
    PROBE_SIZE,
    SEED_SALT,
    SWINGUP_EVALUATION_EVERY,
    SWINGUP_IDS,
    SB3RecordError,
    algorithm_of,
    check_spaces,
    chunk_rows,
    jsonable,
    run_name,
)
from agents.sb3.evaluation import EvaluationMixin
from agents.sb3.models import ActorCriticNets, DQNNets


class Recording(EvaluationMixin):
    """The recorder's logic; :class:`RecordRun` is it as an SB3 ``BaseCallback``."""

    def __init__(self, out: str | Path = "runs/sb3", *, name: str | None = None,
                 weights: str = "auto", probe: Any = None, probe_points: int = PROBE_POINTS,
                 probe_size: int = PROBE_SIZE, record_q: bool = False,
                 checkpoint_every: int = CHECKPOINT_EVERY, evaluation_every: int | None = None,
                 evaluation_steps: int | None = None, solved_threshold: float | None = None,
                 flush_every: int = FLUSH_EVERY, seed: int | None = None, force: bool = False,
                 live: bool = False, verbose: int = 0):
        super().__init__(verbose=verbose)
        if weights not in ("auto", "every", "probe"):
            raise SB3RecordError(f"weights={weights!r}: give 'auto', 'every' (the weights after "
                                 "every gradient step) or 'probe' (decision records on a probe "
                                 "set, the weights every checkpoint_every steps)")
        for label, value, least in (("probe_points", probe_points, 2), ("probe_size", probe_size,
                                    1), ("checkpoint_every", checkpoint_every, 1),
                                    ("flush_every", flush_every, 1)):
            if not isinstance(value, (int, np.integer)) or value < least:
                raise SB3RecordError(f"{label} must be an integer >= {least}, got {value!r}")
        if evaluation_every is not None and (not isinstance(evaluation_every, int)
                                             or evaluation_every < 0):
            raise SB3RecordError(f"evaluation_every must be an integer >= 0 (0: no "
                                 f"evaluations), got {evaluation_every!r}")
        if evaluation_steps is not None and evaluation_steps < 1:
            raise SB3RecordError(f"evaluation_steps must be >= 1, got {evaluation_steps}")
        self.out = Path(out)
        self.run_name = name
        self.weights = weights
        self.probe = None if probe is None else np.asarray(probe, dtype=np.float32)
        if self.probe is not None and (self.probe.ndim != 2 or not len(self.probe)):
            raise SB3RecordError(f"probe must be an array of states [P, observation size], "
                                 f"got shape {list(self.probe.shape)}")
        self.probe_points = int(probe_points)
        self.probe_size = int(probe_size)
        self.record_q = bool(record_q)
        self.checkpoint_every = int(checkpoint_every)
        self.evaluation_every = evaluation_every
        self.evaluation_steps = evaluation_steps
        self.solved_threshold = solved_threshold
        self.flush_every = int(flush_every)
        self.seed = seed
        self.force = bool(force)
        self.live = bool(live)
        self._live = None
        self.path: Path | None = None
        """The run directory (known once ``learn`` has started)."""
        self._lock: contextlib.ExitStack | None = None
        self._group = None
        self._flusher = Flusher("RecordRun flush")
        self._used = False
        self._closed = False
        self._hooks: list = []

    # -- setting up (at the start of learn) ----------------------------------------------------

    def _init_callback(self) -> None:
        from agents.core.store import RunStoreError, read_run_json, run_contents

        if self._used:
            raise SB3RecordError("a RecordRun records one learn() call; give the next learn() "
                                 "a new RecordRun (with another name)")
        self._used = True
        model = self.model
        self.algorithm = algorithm_of(model)
        env = model.get_env()
        if env is None or env.num_envs != 1:
            raise SB3RecordError(f"RecordRun records one environment's transitions in order; "
                                 f"this model trains on {getattr(env, 'num_envs', 0)}: train "
                                 "with a single environment (n_envs=1)")
        if getattr(model, "_vec_normalize_env", None) is not None:
            raise SB3RecordError("the model's observations are normalised by VecNormalize, "
                                 "which the run format's decision models cannot express: "
                                 "train without VecNormalize to record it")
        spec = env.get_attr("spec")[0]
        if spec is None:
            raise SB3RecordError("the environment has no gymnasium spec (it was not made by "
                                 "gymnasium.make), so volatility could not make it again: "
                                 "register it and make it with gymnasium.make")
        check_spaces(self.algorithm, model.observation_space, model.action_space, spec.id)
        self.task = self._task(spec, env)
        self.nets = (DQNNets(model) if self.algorithm == "dqn"
                     else ActorCriticNets(model, self.algorithm))
        mode = self.weights
        if mode == "auto":
            mode = "every" if self.nets.parameters <= AUTO_MAX_PARAMETERS else "probe"
        self.mode = mode
        self.every = 1 if mode == "every" else self.checkpoint_every
        self.records = self.algorithm != "dqn" or mode == "probe" or self.probe is not None
        if self.probe is not None and self.probe.shape[1] != self.task.state_dim:
            raise SB3RecordError(f"probe states have {self.probe.shape[1]} variables; "
                                 f"{spec.id} observes {self.task.state_dim}")
        if self.evaluation_every is None:
            self.evaluation_every = (SWINGUP_EVALUATION_EVERY if self.task.id == "swingup"
                                     else EVALUATION_EVERY)
        if self.seed is None:
            self.seed = int(model.seed) if model.seed is not None else 0
        members = 1 if self.algorithm == "dqn" else self.nets.members
        slug = "swingup" if self.task.id == "swingup" else self.task.slug
        self.path = self.out / (self.run_name or run_name(slug, self.algorithm, members,
                                                          self.seed))
        try:
            held = run_contents(self.path)
            if held and "run.json" in held and not self.force:
                status = "unknown"
                with contextlib.suppress(RunStoreError):
                    status = read_run_json(self.path).get("status", "unknown")
                raise SB3RecordError(f"{self.path} already holds a run (status {status}); "
                                     "give RecordRun force=True to replace it, or another out "
                                     "or name")
            from agents.core.rundir import orphan_error
            from agents.core.store import lock_runs

            orphan = None if self.force or not held else orphan_error(self.path, held)
            if orphan is not None:  # recorded work without its run.json: never written over
                raise orphan

            self._lock = contextlib.ExitStack()
            self._lock.enter_context(lock_runs([self.path]))
        except RunStoreError as error:
            raise SB3RecordError(str(error).replace("--out", "out").replace(
                "--force", "force=True")) from None

    def _task(self, spec: Any, env: Any):
        """The run's task: the swing-up's for its env id, else ``gym-discrete`` (DQN) or
        ``gym`` (the actor-critics)."""
        if spec.id in SWINGUP_IDS:
            from agents.tasks.swingup import SwingUpTask

            physics = env.get_attr("unwrapped")[0].physics
            kwargs = {}
            if self.evaluation_steps is not None:
                kwargs["evaluation_steps"] = int(self.evaluation_steps)
            if self.solved_threshold is not None:
                kwargs["solved_threshold"] = float(self.solved_threshold)
            return SwingUpTask(physics, **kwargs)
        kwargs = {k: v for k, v in (spec.kwargs or {}).items() if k != "render_mode"}
        try:
            json.dumps(kwargs)
        except (TypeError, ValueError):
            raise SB3RecordError(f"{spec.id} was made with settings that JSON cannot hold "
                                 f"({sorted(kwargs)}); run.json must name them: make the "
                                 "environment with plain numbers and strings") from None
        env_id = spec.id
        try:
            if self.algorithm == "dqn":
                from agents.tasks.gym_discrete import GymDiscreteTask

                return GymDiscreteTask(env_id, kwargs, evaluation_steps=self.evaluation_steps,
                                       solved_threshold=self.solved_threshold)
            from agents.tasks.gym_box import GymBoxTask

            limit = spec.max_episode_steps
            return GymBoxTask(env_id, kwargs, evaluation_steps=self.evaluation_steps or limit,
                              exploration_cap=int(limit or 1_000_000),
                              solved_threshold=self.solved_threshold)
        except ValueError as error:
            raise SB3RecordError(str(error)) from None

    def _on_training_start(self) -> None:
        model = self.model
        self.start_updates = int(model._n_updates)
        self.seen = 0  # gradient steps counted by the hooks
        self.updates = 1  # update 0, the initial weights
        self.episodes = 0
        self.replay = 0
        self.pending = False
        self.stepped = False
        self._evaluated = 0
        self.episode_return, self.episode_length, self.episode_updates = 0.0, 0, 0
        self.losses: dict[str, list[float]] = {}
        self.start_time = time.perf_counter()
        self.last_flush = int(model.num_timesteps)
        self.transitions: list[tuple] = []
        self.training: list[dict] = []
        self.evaluations: list[dict] = []
        self.rows: list[list] = []  # [arrays or None, step, episode, replay, decisions]
        self.buffered = 0  # bytes of the weights in self.rows
        self.flush_rows = math.inf  # a flush when this many updates are buffered
        self.initial = {k: np.array(v, copy=True) for k, v in self.nets.arrays().items()}
        self.device = self.nets.device
        opt = self.nets.optimizer
        if self.algorithm == "dqn":
            self._hooks = [opt.register_step_pre_hook(self._before_step),
                           opt.register_step_post_hook(self._after_dqn_step)]
        else:
            self._hooks = [opt.register_step_pre_hook(self._before_step),
                           opt.register_step_post_hook(self._after_critic_step)]

    # -- gradient steps ------------------------------------------------------------------------

    def _before_step(self, optimizer, args, kwargs) -> None:
        if self._group is None:
            self._create()
        if self.pending:  # the previous gradient step (actor-critic) is complete now
            self._record()

    def _after_dqn_step(self, optimizer, args, kwargs) -> None:
        self.seen += 1
        self.stepped = True
        self.replay += 1
        self._record()

    def _after_critic_step(self, optimizer, args, kwargs) -> None:
        self.seen += 1
        self.stepped = True
        self.replay += 1
        self.pending = True

    def _record(self) -> None:
        """Buffer the update just made: a copy of its weights where they are kept (every
        ``every`` updates; the last before a flush gets them at the flush) and its decision
        record."""
        self.pending = False
        decisions = self._decisions() if self.records or self.live else None
        if self._live is not None:
            self._live.add(self.updates, self._live_decisions(decisions))
        if not self.records:
            decisions = None
        arrays = None
        if self.updates % self.every == 0:
            arrays = {k: v.copy() for k, v in self.nets.arrays().items()}
            self.buffered += sum(a.nbytes for a in arrays.values())
        self.rows.append([arrays, int(self.model.num_timesteps), self.episodes, self.replay,
                          decisions])
        self.updates += 1
        self.episode_updates += 1

    def _decisions(self) -> dict[str, np.ndarray]:
        if self.algorithm != "dqn":
            return self.nets.record(self.probe_tensor)
        q = self.nets.q_values(self.probe_tensor)  # [P, A]
        out = {"greedy": q.argmax(1).to(torch.int8).cpu().numpy()[None, None]}
        if self.record_q:
            out["q"] = q.T.to(torch.float16).cpu().numpy()[None, None]
        return out

    def _live_decisions(self, decisions: dict[str, np.ndarray]) -> np.ndarray:
        """What the live view compares: the greedy indices ``[P]`` or the actions ``[A, P]``."""
        return decisions["greedy"][0, 0] if self.algorithm == "dqn" else decisions["action"][0]

    def _train_done(self) -> None:
        """After a ``train`` call: its last gradient step recorded, the count checked against
        SB3's, its losses kept for the episode's training record."""
        self.stepped = False
        if self.pending:
            self._record()
        counted = int(self.model._n_updates) - self.start_updates
        if counted != self.seen:
            raise SB3RecordError(f"SB3 counts {counted} gradient steps where RecordRun saw "
                                 f"{self.seen} optimizer steps; the recorder supports SB3's own "
                                 f"{self.algorithm.upper()}.train (one optimizer step per "
                                 "gradient step)")
        self.replay = 0
        values = getattr(self.model.logger, "name_to_value", {})
        for key in ("train/loss", "train/critic_loss", "train/actor_loss"):
            if key in values:
                self.losses.setdefault(key.split("/")[1], []).append(float(values[key]))

    # -- creating the run ----------------------------------------------------------------------

    def _visited(self) -> np.ndarray:
        return np.stack([t[0] for t in self.transitions]).astype(np.float32)

    def _create(self) -> None:
        """Create the run (at the first gradient step, or at the end without one): the probe
        set, the grid, run.json, the stores; then update 0 and what was buffered."""
        from agents.core.store import RunGroupWriter, StoreSpec, environment_versions, now

        task, algorithm = self.task, self.algorithm
        visited = self._visited() if self.transitions else np.zeros((0, task.state_dim),
                                                                    np.float32)
        records_meta = None
        if algorithm == "dqn":
            if task.id != "swingup" and not task.grid:
                task.choose_grid(visited if len(visited) else np.zeros((1, task.state_dim)))
            if self.mode == "probe" and self.probe is None:
                task.set_grid_points(self.probe_points)  # the probe grid is the default grid
            if self.records:
                if self.probe is not None:
                    probe = self.probe
                    records_meta = {"store": "decisions.zarr", "probe": "probe_state",
                                    "every": 1, "records": ["greedy"] + ["q"] * self.record_q}
                else:
                    probe, grid = task.probe_grid()  # on the angle grid where there is one
                    records_meta = {"store": "decisions.zarr", "probe": "probe_state",
                                    "every": 1, "records": ["greedy"] + ["q"] * self.record_q,
                                    "grid": grid}
        else:
            if not len(visited):
                raise SB3RecordError("no transition before the first gradient step; the probe "
                                     "states are drawn from them: give learning_starts >= 1")
            if self.probe is not None:
                probe, source = self.probe, {"transitions": 0, "rule": "given to RecordRun"}
            else:
                size = min(self.probe_size, len(visited))
                rng = np.random.default_rng(np.random.SeedSequence([self.seed, SEED_SALT, 3]))
                pick = np.sort(rng.choice(len(visited), size=size, replace=False))
                probe = visited[pick]
                source = {"transitions": int(len(visited)),
                          "rule": "probe_size states of the transitions before the first "
                                  "gradient step, drawn without replacement"}
            task.choose_grid(probe.astype(np.float64))
            records_meta = {"store": "decisions.zarr", "probe": "probe_state", "every": 1,
                            "records": ["action", "critic_q"], "probe_from": source}
        if self.live and not self.records:  # the live view's probe grid, not stored
            probe, _ = task.probe_grid(self.probe_points)
        self.probe_states = (np.asarray(probe, np.float32) if self.records or self.live
                             else None)
        self.probe_tensor = (torch.as_tensor(self.probe_states, device=self.device)
                             if self.probe_states is not None else None)
        specs = self.nets.specs()
        chunk = chunk_rows(specs)
        if self.mode == "every":  # whole chunks per flush, about FLUSH_BYTES of them
            row = sum(int(np.prod(a.shape)) * np.dtype(a.dtype).itemsize for a in specs.values())
            self.flush_rows = chunk * max(1, FLUSH_BYTES // (chunk * row))
        stores = {"checkpoints.zarr": StoreSpec("checkpoints", specs, chunk),
                  "replay.zarr": self._replay_spec()}
        if self.records:
            records = self._record_specs()
            stores["decisions.zarr"] = StoreSpec("decisions", records, chunk_rows(records),
                                                 fixed={"probe_state": self.probe_states})
        members = 1 if algorithm == "dqn" else self.nets.members
        meta = {"format": "crowd-volatility-run", "format_version": 2,
                "algorithm": f"sb3-{algorithm}", "task": task.to_meta(), "seed": int(self.seed),
                "ensemble_size": members, "config": self._config(),
                "action_space": dict(task.action_space), "decision_model": self._model_meta(),
                "group": {"seeds": [int(self.seed)], "threads": torch.get_num_threads()},
                "versions": environment_versions(), "created": now()}
        if records_meta is not None:
            meta["decision_records"] = records_meta
        self._group = RunGroupWriter.create(self.path.parent, [self.path.name], [meta], stores,
                                            force=True, checkpoint_every=self.every)
        decisions = self._initial_decisions() if self.records or self.live else None
        if self.live:
            from agents.sb3.live import LiveView, move_tolerance

            bounds = None if algorithm == "dqn" else (self.nets.low, self.nets.high)
            tolerance = None if bounds is None else move_tolerance(*bounds)
            self._live = LiveView(self.logger, tolerance, bounds)
            self._live.add(0, self._live_decisions(decisions))
        if not self.records:
            decisions = None
        self.rows.insert(0, [self.initial, 0, 0, 0, decisions])
        self.initial = None

    def _initial_decisions(self) -> dict[str, np.ndarray]:
        """Update 0's decision record: the current networks are still the initial ones (the
        first gradient step has not been made)."""
        return self._decisions()

    def _replay_spec(self) -> Any:
        from agents.core.store import ArraySpec, StoreSpec

        s = self.task.state_dim
        action = (ArraySpec(("transition",), (), "float32", "the action value")
                  if self.algorithm == "dqn" else
                  ArraySpec(("transition", "action_dim"), (self.nets.action_dim,), "float32",
                            "the action taken (exploration included), environment units"))
        return StoreSpec("transitions", {
            "state": ArraySpec(("transition", "variable"), (s,)),
            "action": action,
            "reward": ArraySpec(("transition",), ()),
            "next_state": ArraySpec(("transition", "variable"), (s,)),
            "terminated": ArraySpec(("transition",), (), "uint8",
                                    "1 where the environment ended the episode (no bootstrap)"),
        }, 10_000)

    def _record_specs(self) -> dict[str, Any]:
        from agents.core.store import ArraySpec

        p = len(self.probe_states)
        if self.algorithm == "dqn":
            a = len(self.task.action_space["values"])
            out = {"greedy": ArraySpec(("update", "member", "probe"), (1, p), "int8",
                                       "the greedy action index (ties to the lowest)")}
            if self.record_q:
                out["q"] = ArraySpec(("update", "member", "action", "probe"), (1, a, p),
                                     "float16", "Q of every action")
            return out
        return {"action": ArraySpec(("update", "action_dim", "probe"),
                                    (self.nets.action_dim, p), "float32",
                                    "the actor's deterministic action at each probe state"),
                "critic_q": ArraySpec(("update", "member", "probe"), (self.nets.members, p),
                                      "float32", "each critic's Q_i(s, pi(s))")}

    def _model_meta(self) -> dict[str, Any]:
        if self.algorithm != "dqn":
            return self.nets.decision_model()
        return {"kind": "mlp", "layers": self.nets.layers(), "activation": self.nets.activation,
                "output": "q", "action_input": False, "parameters": self.nets.names,
                "inputs": [{"name": v.name, "scale": 1.0} for v in self.task.state]}

    def _config(self) -> dict[str, Any]:
        """run.json ``config``: SB3's hyper-parameters and the recorder's settings."""
        import stable_baselines3

        model = self.model
        config: dict[str, Any] = {"library": "stable-baselines3",
                                  "library_version": stable_baselines3.__version__,
                                  "sb3_class": type(model).__name__,
                                  "policy": type(model.policy).__name__,
                                  "total_steps": int(model._total_timesteps)}
        for key in HYPERPARAMETERS:
            if hasattr(model, key):
                config[key] = jsonable(getattr(model, key))
        freq = getattr(model, "train_freq", None)
        if freq is not None:
            config["train_freq"] = [int(freq.frequency), str(freq.unit.value)]
        config["policy_kwargs"] = jsonable(dict(model.policy_kwargs or {}))
        if self.algorithm != "dqn":
            config["n_critics"] = self.nets.members
            config["action_noise"] = jsonable(getattr(model, "action_noise", None))
        threshold = float(self.task.solved_threshold)
        if math.isfinite(threshold):
            config["solved_threshold"] = threshold
        config.update({"evaluation_every": int(self.evaluation_every),
                       "evaluation_steps": int(self.task.evaluation_steps),
                       "weights": self.mode, "parameters": int(self.nets.parameters),
                       "flush_every": self.flush_every, "record_q": self.record_q,
                       "probe_points": self.probe_points if self.algorithm == "dqn" else None,
                       "probe_size": self.probe_size if self.algorithm != "dqn" else None})
        return config

    # -- writing -------------------------------------------------------------------------------

    def _take(self) -> tuple:
        """What was buffered since the last flush, the buffers emptied. The last update gets
        its weights now (the networks have not moved since it: flushes are between
        ``train`` calls), as the format keeps them at every flush."""
        rows = self.rows
        if rows and rows[-1][0] is None:
            rows[-1][0] = {k: v.copy() for k, v in self.nets.arrays().items()}
        batch = (rows, self.transitions, self.training, self.evaluations)
        self._evaluated += len(self.evaluations)
        self.buffered = 0
        self.rows, self.transitions, self.training, self.evaluations = [], [], [], []
        return batch

    def _write(self, batch: tuple) -> None:
        """Hand ``batch`` to the run's writer and flush it (crash-safe: data, then
        ``run.json``). Runs in the flush thread; its error is raised by :meth:`_join`."""
        write_batch(self._group, *batch)

    def _join(self) -> None:
        """Wait for the flush in progress; raise its error, if it had one."""
        error = self._flusher.join()
        if error is not None:
            raise SB3RecordError(f"writing {self.path} failed: {type(error).__name__}: "
                                 f"{error}") from error

    def _flush(self, background: bool = True) -> None:
        """Flush what was buffered: in a thread of its own while training goes on (the
        previous flush finished first), or here (``background=False``)."""
        self._join()
        batch = self._take()
        self.last_flush = int(self.model.num_timesteps)
        self._flusher.run(self._write, batch, background)
        if not background:
            self._join()

    def _on_training_end(self) -> None:
        if self.stepped:
            self._train_done()
        self._remove_hooks()
        if self._group is None:  # no gradient step at all: update 0 only
            self._create()
        self.close("complete")

    def _remove_hooks(self) -> None:
        for handle in self._hooks:
            handle.remove()
        self._hooks = []

    def close(self, status: str = "complete", error: str | None = None) -> None:
        """Flush (unless ``status`` is ``failed``), set the run's status and release its lock.
        ``learn`` calls it at its end; a ``with RecordRun(...) as record:`` block calls it with
        ``failed`` when ``learn`` raises (without that, the run is left as a killed process
        leaves it: readable up to its last flush, status ``running``)."""
        if self._closed:
            return
        self._closed = True
        self._remove_hooks()
        try:
            if self._group is not None:
                try:
                    self._join()
                except SB3RecordError:
                    if status != "failed":
                        raise
                if status != "failed":
                    self._flush(background=False)
                self._group.finish(status, error=error)
                if self.verbose:
                    counts = self._group.runs[0].meta["counts"]
                    print(printable(f"RecordRun: {self.path}: {counts['updates']} updates, "
                                    f"{counts['checkpoints']} with weights, "
                                    f"{counts['transitions']} transitions, "
                                    f"{counts['evaluations']} evaluations"))
        finally:
            if self._lock is not None:
                self._lock.close()
                self._lock = None

    def __enter__(self):
        return self

    def __exit__(self, kind, error, traceback) -> bool:
        if error is not None:
            self.close("failed", error=f"{kind.__name__}: {error}")
        else:
            self.close("complete")
        return False
