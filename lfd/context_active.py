"""Active learning of context-conditioned (Bayesian) ProMPs, thesis Section 7.4.

A teacher demonstrates a trajectory ``τ (T, D)`` for a context ``s (D_s,)``; the learner models
``p(s, w)`` over the context and the ProMP weights and asks for the next context where its
*epistemic* uncertainty about ``p(w | s)`` is largest:

* model (Section 7.4.1): ProMP with ``M = 20`` RBFs of width ``h = ((T−1)/M)²``, a Bayesian GMM over
  ``w̃ = [s, w]`` with scikit-learn's defaults, a diagonal covariance prior of standard deviation 0.1
  for the contexts and 1 for the weights, at most 5 components and strictly fewer than the
  demonstrations when there are fewer than 6 (:func:`anticipatory.lfd.bgmm.effective_components`);
* score: the epistemic part of ``p(w | s)`` moment-matched to a GMM (Eq. 7.19,
  :meth:`anticipatory.lfd.bgmm.BayesianGMM.decompose`) and its entropy by the Chernoff-α lower bound with
  α = 1/2, the Bhattacharyya bound (Eqs. 7.20–7.21, :func:`anticipatory.lfd.entropy.chernoff_entropy_lower_bound`);
* search: argmax over a finite candidate set (the grid or database of the 1D and 2D studies) or by
  hyperopt's tree-structured Parzen estimator in a box (the 3D study).

Baselines behind the same :class:`ContextModel` interface (Section 7.4.1): ``random`` (same BGMM,
uniform query), ``gp`` (GP regression context → trajectory, squared-exponential kernel with length
scale 1 and output variance 0.1², query where the predictive variance is largest) and ``conkey19``
(Conkey & Hermans 2019 adapted to external contexts: an incrementally grown GMM over ``[s, w]``,
query the context farthest in Mahalanobis distance from every component, outlier rule β = 3).

A :class:`Task` (context space, ``demonstrate``, ``execute``, ``cost``) plugs in any teacher,
including a person (see :mod:`anticipatory.lfd.cli`). :class:`ActiveLearningSession` runs the loop and
checkpoints its whole state atomically after every demonstration, so a killed run resumes where it
stopped with the same result as an uninterrupted one.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from anticipatory.control.options import Option
from anticipatory.lfd.context_models import (
    BGMMContextModel,
    Conkey19Model,
    ContextModel,
    GPContextModel,
    ModelSetup,
    Readout,
    Strategy,
    epistemic_entropy,
    make_model,
)
from anticipatory.lfd.io import clean_stale_temps, commit_temp, directory_lock, to_jsonable, write_temp
from anticipatory.lfd.tasks import task_fingerprint

__all__ = [
    "Strategy",
    "Search",
    "ContextSpace",
    "Task",
    "ContextModel",
    "BGMMContextModel",
    "GPContextModel",
    "Conkey19Model",
    "make_model",
    "epistemic_entropy",
    "Readout",
    "lock_timeout",
    "argmax_candidates",
    "argmax_tpe",
    "LoopConfig",
    "ActiveLearningSession",
    "SessionCorrupt",
    "SessionConflict",
    "SavedState",
    "read_state",
    "held_out_error",
    "stopping_point",
]




class Search(Option):
    """How the score is maximised over the context space."""

    GRID = "grid"  #: exhaustive over the finite candidate set
    TPE = "tpe"  #: hyperopt's tree-structured Parzen estimator over the box


# ------------------------------------------------------------------------------------ tasks
@dataclass(frozen=True)
class ContextSpace:
    """A box of contexts ``bounds (D_s, 2)`` and optionally a finite candidate set ``(M, D_s)``.

    With ``candidates`` (a database of demonstrations, Section 7.4.2's 1D and 2D studies) every
    query is one of them and each is asked at most once; without, queries are anywhere in the box.
    ``names`` label the dimensions.
    """

    bounds: np.ndarray
    candidates: np.ndarray | None = None
    names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        b = np.asarray(self.bounds, dtype=np.float64)
        if b.ndim != 2 or b.shape[1] != 2 or not np.all(np.isfinite(b)) or np.any(b[:, 1] <= b[:, 0]):
            raise ValueError(f"bounds must be a finite (D_s, 2) array with low < high, got {b.tolist()}")
        object.__setattr__(self, "bounds", b)
        if self.candidates is not None:
            c = np.asarray(self.candidates, dtype=np.float64)
            if c.ndim != 2 or c.shape[1] != b.shape[0] or c.shape[0] < 1 or not np.all(np.isfinite(c)):
                raise ValueError(f"candidates must be a finite (M, {b.shape[0]}) array, got {c.shape}")
            object.__setattr__(self, "candidates", c)
        if not self.names:
            object.__setattr__(self, "names", tuple(f"s{i}" for i in range(b.shape[0])))
        if len(self.names) != b.shape[0]:
            raise ValueError(f"names must have {b.shape[0]} entries, got {self.names}")

    @property
    def dim(self) -> int:
        return int(self.bounds.shape[0])

    def grid(self, n_per_dim: int) -> np.ndarray:
        """``n_per_dim ** D_s`` evenly spaced contexts of the box, (M, D_s)."""
        axes = [np.linspace(lo, hi, n_per_dim) for lo, hi in self.bounds]
        return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, self.dim)

    def sample(self, rng: np.random.Generator, n: int = 1) -> np.ndarray:
        """``n`` uniform contexts of the box, (n, D_s)."""
        return rng.uniform(self.bounds[:, 0], self.bounds[:, 1], size=(n, self.dim))

    def contains(self, s: np.ndarray, atol: float = 1e-9) -> bool:
        s = np.asarray(s, dtype=np.float64).reshape(-1)
        return bool(
            s.shape == (self.dim,)
            and np.all(np.isfinite(s))
            and np.all(s >= self.bounds[:, 0] - atol)
            and np.all(s <= self.bounds[:, 1] + atol)
        )


@runtime_checkable
class Task(Protocol):
    """What the active learner needs from a task (the pouring tasks, a synthetic one, a person).

    * ``context_space``: a :class:`ContextSpace`;
    * ``trajectory_shape``: ``(T, D)`` of every demonstration;
    * ``demonstrate(s) -> (T, D)`` array: the teacher's trajectory for context ``s (D_s,)``;
    * ``execute(trajectory, s) -> outcome``: run the learned trajectory ``(T, D)`` for context ``s``
      (a simulation, a robot); the outcome is whatever ``cost`` needs;
    * ``cost(s, outcome) -> float``: the task cost (Section 7.4.2: |balls in the mug − desired|);
    * ``test_contexts() -> (M, D_s)``: where the task cost is averaged;
    * ``entropy_contexts() -> (M, D_s)``: where the mean epistemic entropy is averaged.

    ``execute`` takes the trajectory rather than the model so that a task never depends on how the
    policy was learned. Optionally ``reference() -> (contexts (M, D_s), trajectories (M, T, D))`` or
    ``None``: demonstrations (a database) for the physics-free proxy metric ``traj_error``
    (:func:`held_out_error`) recorded beside the task cost.
    """

    context_space: ContextSpace
    trajectory_shape: tuple[int, int]

    def demonstrate(self, s: np.ndarray) -> np.ndarray: ...

    def execute(self, trajectory: np.ndarray, s: np.ndarray) -> Any: ...

    def cost(self, s: np.ndarray, outcome: Any) -> float: ...

    def test_contexts(self) -> np.ndarray: ...

    def entropy_contexts(self) -> np.ndarray: ...


# ------------------------------------------------------------------------------------ search
def argmax_candidates(score: Callable[[np.ndarray], np.ndarray], candidates: np.ndarray,
                      exclude: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Best of ``candidates (M, D_s)`` under ``score``, skipping rows flagged in ``exclude (M,)``."""
    values = np.asarray(score(candidates), dtype=np.float64).reshape(-1)
    if values.shape[0] != candidates.shape[0]:
        raise ValueError("score must return one value per candidate")
    if exclude is not None:
        values = np.where(exclude, -np.inf, values)
    values = np.where(np.isnan(values), -np.inf, values)
    if not np.isfinite(values).any():
        raise ValueError("no admissible candidate left (all asked already or scores not finite)")
    i = int(np.argmax(values))
    return candidates[i].copy(), float(values[i])


def argmax_tpe(score: Callable[[np.ndarray], np.ndarray], bounds: np.ndarray, n_evals: int,
               rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """Maximise ``score`` over the box ``bounds (D_s, 2)`` with hyperopt's TPE (Section 7.4.2, 3D)."""
    from hyperopt import STATUS_OK, Trials, fmin, hp, tpe

    space = [hp.uniform(f"s{i}", float(lo), float(hi)) for i, (lo, hi) in enumerate(bounds)]

    def objective(x):
        v = float(np.asarray(score(np.asarray(x, dtype=np.float64)[None]))[0])
        return {"loss": -v if np.isfinite(v) else 1e300, "status": STATUS_OK}

    trials = Trials()
    best = fmin(objective, space, algo=tpe.suggest, max_evals=int(n_evals), trials=trials,
                rstate=np.random.default_rng(int(rng.integers(2**32))), show_progressbar=False)
    s = np.array([best[f"s{i}"] for i in range(bounds.shape[0])])
    return s, -float(min(trials.losses()))


# ------------------------------------------------------------------------------------ the loop
@dataclass(frozen=True)
class LoopConfig:
    """Settings of one active-learning run (Section 7.4.2 defaults)."""

    strategy: str = "ours"
    n_init: int = 2
    n_basis: int = 20
    n_components: int = 5
    search: str = "grid"
    tpe_evals: int = 60
    eval_at: tuple[int, ...] | None = None  #: requested-demo counts where the task cost is measured (None: all)
    seed: int = 0
    setup: str = "standardized"  #: BGMM-ProMP set-up (:class:`anticipatory.lfd.context_models.ModelSetup`)
    #: executed trajectory of the BGMM-ProMP (:class:`anticipatory.lfd.context_models.Readout`); sessions
    #: saved before this setting existed were run with ``"mean"`` and are loaded so
    readout: str = "mode"

    def __post_init__(self) -> None:
        Strategy.parse(self.strategy, "strategy")
        Search.parse(self.search, "search")
        ModelSetup.parse(self.setup, "setup")
        Readout.parse(self.readout, "readout")
        if self.n_init < 2:
            raise ValueError(f"n_init must be >= 2 (the BGMM needs two demonstrations), got {self.n_init}")
        if self.eval_at is not None:
            object.__setattr__(self, "eval_at", tuple(int(i) for i in self.eval_at))


def lock_timeout() -> float:
    """Seconds a commit waits for the session folder's lock: ``LFD_LOCK_TIMEOUT`` (default 600).

    Raises:
        ValueError: ``LFD_LOCK_TIMEOUT`` is set but not a non-negative finite number.
    """
    raw = os.environ.get("LFD_LOCK_TIMEOUT")
    if raw is None or raw.strip() == "":
        return 600.0
    try:
        value = float(raw)
    except ValueError:
        value = float("nan")
    if not (math.isfinite(value) and value >= 0):
        raise ValueError(f"LFD_LOCK_TIMEOUT must be a non-negative number of seconds, got {raw!r}")
    return value


class SessionCorrupt(ValueError):
    """The session folder holds a state that cannot be read (or one recorded under another task)."""


class SessionConflict(RuntimeError):
    """Another writer committed to the session folder since this session was read (re-read it)."""


_STATE = "state.npz"
_MODEL = "model.pt"
_SESSION_FILES = (_STATE, _MODEL, "session.json")


@dataclass(frozen=True)
class SavedState:
    """The parsed ``state.npz`` of a session folder: ``meta`` (JSON), ``contexts (N, D_s)``,
    ``trajectories (N, T, D)`` and the SHA-256 ``digest`` of the file's bytes."""

    meta: dict
    contexts: np.ndarray
    trajectories: np.ndarray
    digest: str


def _require(cond: bool, path: Path, what: str) -> None:
    if not cond:
        raise SessionCorrupt(f"{path} is not a valid session state: {what}")


def read_state(directory: str | os.PathLike) -> SavedState:
    """Read and validate ``DIRECTORY/state.npz`` without any task (never unpickles, never imports).

    Raises ``FileNotFoundError`` if missing, ``OSError`` if unreadable and :class:`SessionCorrupt`
    for anything else (truncated, not an ``.npz``, missing keys, malformed JSON, bad shapes, NaN).
    """
    path = Path(directory) / _STATE
    if not path.is_file():
        raise FileNotFoundError(f"no session in {directory} (missing {_STATE})")
    data = path.read_bytes()
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            missing = {"meta", "contexts", "trajectories"} - set(z.files)
            _require(not missing, path, f"missing arrays {sorted(missing)}")
            meta = json.loads(str(z["meta"][()]))
            contexts, trajectories = np.asarray(z["contexts"]), np.asarray(z["trajectories"])
    except SessionCorrupt:
        raise
    except Exception as exc:  # BadZipFile, EOFError, JSONDecodeError, ValueError (pickles) ...
        raise SessionCorrupt(f"cannot read {path}: {type(exc).__name__}: {exc}") from exc
    _require(isinstance(meta, dict), path, "meta is not a JSON object")
    _require(isinstance(meta.get("config"), dict), path, "meta.config missing")
    _require(isinstance(meta.get("rng"), dict), path, "meta.rng missing")
    hist = meta.get("history")
    _require(isinstance(hist, list) and all(isinstance(h, dict) for h in hist), path, "meta.history not a list")
    for arr, nd, name in ((contexts, 2, "contexts"), (trajectories, 3, "trajectories")):
        _require(arr.ndim == nd and arr.dtype.kind == "f", path, f"{name} must be a {nd}-D float array")
        _require(bool(np.all(np.isfinite(arr))), path, f"{name} contains NaN/inf")
    _require(contexts.shape[0] == trajectories.shape[0], path, "contexts and trajectories differ in length")
    src = meta.get("sources", [])
    _require(isinstance(src, list) and len(src) in (0, contexts.shape[0]), path, "meta.sources malformed")
    return SavedState(meta, contexts.astype(np.float64), trajectories.astype(np.float64),
                      hashlib.sha256(data).hexdigest())


def _fingerprint_diff(saved: dict, task: Task) -> list[str]:
    now = to_jsonable(task_fingerprint(task))
    return [f"{k}: saved {saved.get(k)!r}, task {now[k]!r}" for k in ("trajectory_shape", "bounds", "names",
                                                                     "candidates") if saved.get(k) != now[k]]


@dataclass
class ActiveLearningSession:
    """State of an active-learning run: demonstrations, history and the random generator.

    ``contexts (N, D_s)`` and ``trajectories (N, T, D)`` are the demonstrations so far (the first
    ``n_init`` random); ``history`` has one record per model (after the initial demonstrations and
    after every requested one): ``n_requested``, ``query`` and its ``score``, ``mean_entropy`` (the
    BGMM epistemic entropy averaged over the task's entropy contexts, for every strategy so that the
    curves are comparable), ``cost`` (mean task cost over the test contexts, when measured). The
    random generator is a ``numpy`` PCG64 whose state is saved with the rest.

    With a ``directory``, :meth:`save` writes everything into one ``state.npz`` atomically
    (temporary file, fsync, rename) and the fitted model to ``model.pt``; :meth:`load` reads it back.
    """

    task: Task
    config: LoopConfig
    directory: Path | None = None
    contexts: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    trajectories: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 0)))
    history: list[dict] = field(default_factory=list)
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    sources: list[str] = field(default_factory=list)
    task_spec: dict | None = None  #: how the task was named and constructed (stored in state.npz)
    _base_digest: str | None = field(default=None, repr=False, compare=False)  #: state.npz this was read from

    # -------------------------------------------------------------- construction & persistence
    @classmethod
    def create(cls, task: Task, config: LoopConfig, directory: str | os.PathLike | None = None,
               *, initial: bool = True, task_spec: dict | None = None) -> ActiveLearningSession:
        """A new session; with ``initial`` the ``n_init`` random demonstrations are taken now.

        With a ``directory`` that already holds a state, saving raises :class:`SessionConflict`
        (build the session without a directory, then set it and ``save(replace=True)``).
        ``task_spec`` (JSON) is stored with the state (the CLI keeps the task name there)."""
        if not isinstance(task, Task):
            raise TypeError(f"task must implement the Task protocol, got {type(task).__name__}")
        T, D = task.trajectory_shape
        sess = cls(task=task, config=config, directory=Path(directory) if directory is not None else None,
                   contexts=np.zeros((0, task.context_space.dim)), trajectories=np.zeros((0, T, D)),
                   rng=np.random.default_rng(config.seed), task_spec=task_spec)
        if initial:
            sess.initialize()
        return sess

    @classmethod
    def load(cls, task: Task, directory: str | os.PathLike, state: SavedState | None = None) -> ActiveLearningSession:
        """Read a session saved by :meth:`save` (``state``: an already parsed :func:`read_state`).

        Raises :class:`SessionCorrupt` when the state cannot be read or was recorded under a task
        with another fingerprint (trajectory shape, context box, names, candidate set).
        """
        directory = Path(directory)
        st = read_state(directory) if state is None else state
        path = directory / _STATE
        meta = st.meta
        try:
            # a state saved before the readout setting existed executed the GMR mean
            cfg = LoopConfig(**{"readout": Readout.MEAN.value, **meta["config"]})
        except (TypeError, ValueError) as exc:
            raise SessionCorrupt(f"{path}: invalid loop settings: {exc}") from exc
        fp = meta.get("task_fingerprint")
        diff = _fingerprint_diff(fp, task) if isinstance(fp, dict) else []
        T, D = (int(v) for v in task.trajectory_shape)
        if st.trajectories.shape[1:] != (T, D):
            diff.append(f"trajectories {st.trajectories.shape[1:]} vs trajectory_shape {(T, D)}")
        if st.contexts.shape[1] != task.context_space.dim:
            diff.append(f"contexts of dimension {st.contexts.shape[1]} vs {task.context_space.dim}")
        if diff:
            raise SessionCorrupt(f"{path} was recorded under another task ({'; '.join(dict.fromkeys(diff))})")
        rng = np.random.default_rng()
        try:
            rng.bit_generator.state = meta["rng"]
        except (TypeError, ValueError, KeyError) as exc:
            raise SessionCorrupt(f"{path}: invalid random-generator state: {exc}") from exc
        sources = [str(v) for v in meta.get("sources", [])] or ["?"] * st.contexts.shape[0]
        spec = meta.get("task")
        sess = cls(task=task, config=cfg, directory=directory, contexts=st.contexts, trajectories=st.trajectories,
                   history=meta["history"], rng=rng, sources=sources,
                   task_spec=spec if isinstance(spec, dict) else None)
        sess._base_digest = st.digest
        return sess

    def _state_bytes(self) -> bytes:
        meta = {"config": asdict(self.config), "history": self.history, "rng": self.rng.bit_generator.state,
                "sources": self.sources, "task": self.task_spec, "task_fingerprint": task_fingerprint(self.task),
                "version": 2}
        buf = io.BytesIO()
        np.savez(buf, contexts=self.contexts, trajectories=self.trajectories,
                 meta=np.array(json.dumps(to_jsonable(meta), allow_nan=False)))
        return buf.getvalue()

    def save(self, *, replace: bool = False) -> None:
        """Commit the session to its directory (no-op without one).

        Under the folder's advisory lock (:func:`anticipatory.lfd.io.directory_lock`): stale temporaries of
        killed writers are removed, the state on disk is re-read and must be the one this session
        was loaded from (else :class:`SessionConflict`: another process committed meanwhile; with
        ``replace`` any existing state is overwritten), then ``state.npz`` is replaced atomically
        (the commit point). ``model.pt`` (the last fitted BGMM model, with ``n_demos`` and the
        ``state_sha256`` it belongs to) is written to a temporary file before and renamed after
        the commit, so it never describes demonstrations that are not in ``state.npz``.
        """
        if self.directory is None:
            return
        data = self._state_bytes()
        digest = hashlib.sha256(data).hexdigest()
        model = getattr(self, "_model", None)
        mbytes = None
        if (isinstance(model, BGMMContextModel) and model.promp is not None
                and getattr(self, "_model_n", None) == self.n_demos):
            mbuf = io.BytesIO()
            torch.save({"n_demos": int(self.n_demos), "state_sha256": digest, **model.state_dict()}, mbuf)
            mbytes = mbuf.getvalue()
        self.directory.mkdir(parents=True, exist_ok=True)
        path = self.directory / _STATE
        with directory_lock(self.directory, timeout=lock_timeout()):
            clean_stale_temps(self.directory, _SESSION_FILES)
            on_disk = hashlib.sha256(path.read_bytes()).hexdigest() if path.exists() else None
            if not replace and on_disk != self._base_digest:
                raise SessionConflict(f"{path} was changed by another process since it was read"
                                      if on_disk is not None and self._base_digest is not None
                                      else f"{self.directory} already holds a session state")
            mtmp = write_temp(self.directory / _MODEL, mbytes) if mbytes is not None else None
            try:
                commit_temp(write_temp(path, data), path)  # the commit point
            except BaseException:
                if mtmp is not None and mtmp.exists():
                    mtmp.unlink()
                raise
            self._base_digest = digest
            if mtmp is not None:
                commit_temp(mtmp, self.directory / _MODEL)

    def saved_model_state(self) -> dict | None:
        """The state dict in ``model.pt`` if it belongs to the committed state this session holds
        (its ``state_sha256`` matches), else ``None`` (missing, stale or unreadable)."""
        if self.directory is None or self._base_digest is None:
            return None
        try:
            sd = torch.load(self.directory / _MODEL, weights_only=True)
        except Exception:
            return None
        return sd if isinstance(sd, dict) and sd.get("state_sha256") == self._base_digest else None

    # -------------------------------------------------------------- the loop
    @property
    def n_demos(self) -> int:
        return int(self.contexts.shape[0])

    @property
    def n_requested(self) -> int:
        return max(self.n_demos - self.config.n_init, 0)

    def _fit_seed(self) -> int:
        return int(np.random.SeedSequence([self.config.seed, self.n_demos]).generate_state(1)[0])

    def _make(self, strategy: str) -> ContextModel:
        return make_model(strategy, self.config.n_basis, self.config.n_components, setup=self.config.setup,
                          context_bounds=self.task.context_space.bounds, readout=self.config.readout)

    def fit(self) -> ContextModel:
        """Fit the strategy's model on the current demonstrations (deterministic given the data)."""
        model = self._make(self.config.strategy)
        model.fit(self.contexts, self.trajectories, seed=self._fit_seed())
        self._model = model
        self._model_n = self.n_demos  # save() writes model.pt only for the demonstrations it was fitted on
        return model

    def _asked(self, candidates: np.ndarray) -> np.ndarray:
        if self.n_demos == 0:
            return np.zeros(candidates.shape[0], dtype=bool)
        d = np.abs(candidates[:, None, :] - self.contexts[None, :, :]).max(-1)  # (M, N)
        return (d < 1e-9).any(1)

    def _random_context(self) -> np.ndarray:
        space = self.task.context_space
        if space.candidates is not None:
            free = np.flatnonzero(~self._asked(space.candidates))
            if free.size == 0:
                raise ValueError("every candidate context has been demonstrated already")
            return space.candidates[int(self.rng.choice(free))].copy()
        return space.sample(self.rng, 1)[0]

    def add_demonstration(self, s: np.ndarray, trajectory: np.ndarray, source: str = "task") -> None:
        """Append a validated demonstration (does not save)."""
        if np.iscomplexobj(s) or np.iscomplexobj(trajectory):
            raise ValueError("context and trajectory must be real (got a complex array)")
        s = np.asarray(s, dtype=np.float64).reshape(-1)
        tr = np.asarray(trajectory, dtype=np.float64)
        if not self.task.context_space.contains(s):
            raise ValueError(f"context {s.tolist()} is outside the task's context space "
                             f"{self.task.context_space.bounds.tolist()}")
        if tr.shape != tuple(self.task.trajectory_shape):
            raise ValueError(f"trajectory must have shape {tuple(self.task.trajectory_shape)}, got {tr.shape}")
        if not np.all(np.isfinite(tr)):
            raise ValueError("trajectory must be finite")
        self.contexts = np.concatenate([self.contexts, s[None]], 0)
        self.trajectories = np.concatenate([self.trajectories, tr[None]], 0)
        self.sources.append(source)

    def find_duplicate(self, s: np.ndarray, trajectory: np.ndarray) -> int | None:
        """Index of a stored demonstration with exactly this context ``(D_s,)`` and trajectory
        ``(T, D)``, or ``None``."""
        s = np.asarray(s, dtype=np.float64).reshape(1, -1)
        tr = np.asarray(trajectory, dtype=np.float64)
        if self.n_demos == 0 or tr.shape != self.trajectories.shape[1:] or s.shape[1] != self.contexts.shape[1]:
            return None
        same = np.all(self.contexts == s, axis=1) & np.all(self.trajectories == tr[None], axis=(1, 2))
        hits = np.flatnonzero(same)
        return int(hits[0]) if hits.size else None

    def evaluate(self, model: ContextModel, with_cost: bool | None = None) -> dict[str, Any]:
        """Mean BGMM epistemic entropy over the entropy contexts and the mean task cost over the test
        contexts (when ``with_cost``; ``None``: when the number of requested demonstrations is in
        ``config.eval_at``, or always if that is ``None``)."""
        rec: dict[str, Any] = {"n_demos": self.n_demos, "n_requested": self.n_requested}
        ent_model = model if isinstance(model, BGMMContextModel) else None
        if ent_model is None:
            ent_model = self._make(Strategy.OURS.value).fit(self.contexts, self.trajectories, seed=self._fit_seed())
        ent_contexts = self.task.entropy_contexts()
        rec["mean_entropy"] = float(np.mean(ent_model.score(ent_contexts)))
        rec["epistemic_ratio_max"] = float(np.max(ent_model.epistemic_ratio(ent_contexts)))
        reference = getattr(self.task, "reference", None)
        ref = reference() if callable(reference) else None
        if ref is not None:  # the physics-free proxy: error to the held-out demonstrations
            rec["traj_error"] = held_out_error(model, *ref, self.contexts)
        due = self.config.eval_at is None or self.n_requested in self.config.eval_at
        if with_cost if with_cost is not None else due:
            S = self.task.test_contexts()
            trajs = model.trajectory(S)
            costs = [float(self.task.cost(s, self.task.execute(tr, s))) for s, tr in zip(S, trajs)]
            rec["cost"] = float(np.mean(costs))
            rec["costs"] = costs
        return rec

    def initialize(self) -> None:
        """Take the ``n_init`` random demonstrations, fit, evaluate, save."""
        if self.n_demos:
            raise ValueError("session already initialised")
        for _ in range(self.config.n_init):
            s = self._random_context()
            self.add_demonstration(s, self.task.demonstrate(s), "initial")
        self._record(self.fit(), query=None, score=None)

    def _record(self, model: ContextModel, query, score) -> None:
        t0 = time.perf_counter()
        rec = self.evaluate(model)
        score = None if score is None or not math.isfinite(float(score)) else float(score)  # JSON-safe
        rec.update(query=None if query is None else np.asarray(query).tolist(), score=score,
                   eval_seconds=time.perf_counter() - t0)
        self.history.append(rec)
        self.save()

    def query(self, model: ContextModel | None = None) -> tuple[np.ndarray, float]:
        """Next context to demonstrate and its score (entropy / variance / distance; NaN: random)."""
        model = model if model is not None else self.fit()
        space = self.task.context_space
        if Strategy.parse(self.config.strategy) is Strategy.RANDOM:
            return self._random_context(), float("nan")
        if space.candidates is not None and Search.parse(self.config.search) is Search.GRID:
            return argmax_candidates(model.score, space.candidates, exclude=self._asked(space.candidates))
        if Search.parse(self.config.search) is Search.GRID:
            return argmax_candidates(model.score, space.grid(max(2, int(round(400 ** (1 / space.dim))))))
        return argmax_tpe(model.score, space.bounds, self.config.tpe_evals, self.rng)

    def step(self, model: ContextModel | None = None) -> dict[str, Any]:
        """Query, ask the task's teacher, refit, evaluate and checkpoint; returns the new record."""
        if not self.n_demos:
            raise ValueError("session not initialised")
        s, score = self.query(model)
        self.add_demonstration(s, self.task.demonstrate(s), "task")
        self._record(self.fit(), query=s, score=score)
        return self.history[-1]

    def run(self, n_requested: int, *, progress: bool = False,
            on_step: Callable[[ActiveLearningSession], None] | None = None) -> list[dict]:
        """Continue until ``n_requested`` demonstrations were requested (resumes a partial run)."""
        if not self.n_demos:
            self.initialize()
        todo = max(0, int(n_requested) - self.n_requested)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=int(n_requested), initial=self.n_requested, desc=f"{self.config.strategy}")
        for _ in range(todo):
            self.step()
            if bar is not None:
                bar.update(1)
            if on_step is not None:
                on_step(self)
        if bar is not None:
            bar.close()
        return self.history


def stopping_point(history: Sequence[dict], threshold: float = 1.0, patience: int = 2) -> int | None:
    """Requested-demonstration count at which more demonstrations are unlikely to help, or ``None``.

    The rule (beyond the thesis; its Section 7.5 names when to stop asking as future work): the
    largest epistemic-to-aleatoric variance ratio over the context space
    (:meth:`anticipatory.lfd.context_models.BGMMContextModel.epistemic_ratio`, recorded as
    ``epistemic_ratio_max``) has stayed below ``threshold`` for ``patience`` consecutive models:
    nowhere would a demonstration remove more than that fraction of the demonstrations' own
    variability. The default 1 is the natural unit: everywhere the model's ignorance is already
    smaller than the variability between the teacher's own demonstrations. Returns the
    ``n_requested`` of the first model of that run.
    """
    if not (threshold > 0 and math.isfinite(threshold)):
        raise ValueError(f"threshold must be a positive float, got {threshold!r}")
    if not isinstance(patience, int) or patience < 1:
        raise ValueError(f"patience must be a positive int, got {patience!r}")
    run = 0
    for i, h in enumerate(history):
        r = h.get("epistemic_ratio_max")
        run = run + 1 if r is not None and r < threshold else 0
        if run >= patience:
            return int(history[i - patience + 1]["n_requested"])
    return None


def held_out_error(model: ContextModel, contexts: np.ndarray, trajectories: np.ndarray,
                   demonstrated: np.ndarray) -> float:
    """Mean over the reference contexts not yet demonstrated of the RMS error (task units) between
    the model's mean trajectory and the reference demonstration there.

    Args:
        model: a fitted :class:`ContextModel`.
        contexts: (M, D_s) reference contexts (e.g. a whole demonstration database).
        trajectories: (M, T, D) their demonstrations.
        demonstrated: (N, D_s) contexts already demonstrated (left out of the mean).
    """
    S = np.asarray(contexts, dtype=np.float64)
    Y = np.asarray(trajectories, dtype=np.float64)
    d = np.asarray(demonstrated, dtype=np.float64).reshape(-1, S.shape[1])
    held = ~(np.abs(S[:, None, :] - d[None, :, :]).max(-1) < 1e-9).any(1) if d.size else np.ones(len(S), bool)
    if not held.any():
        raise ValueError("every reference context has been demonstrated: no held-out demonstration left")
    pred = model.trajectory(S[held])  # (M', T, D)
    return float(np.sqrt(((pred - Y[held]) ** 2).mean(axis=(1, 2))).mean())


def curves(history: Sequence[dict], key: str) -> tuple[np.ndarray, np.ndarray]:
    """``(n_requested, values)`` of a history key where present."""
    pts = [(h["n_requested"], h[key]) for h in history if h.get(key) is not None]
    if not pts:
        return np.zeros(0), np.zeros(0)
    a = np.array(pts, dtype=np.float64)
    return a[:, 0], a[:, 1]
