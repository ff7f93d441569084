"""Decision models: turn a run's stored weights into values over states, one module per kind.

A run's ``run.json`` names its model in ``decision_model.kind`` (``docs/run-format.md``). Each
kind is a class registered with :func:`register`, built from a run's (version-2) metadata by
its ``from_meta(meta, where)``, and evaluated through the interface of :class:`DecisionModel`;
:func:`model_for` gives a run's model. The built-in kinds are ``mlp`` (:mod:`.mlp`), the swing-up
Q-network of the paper, ``cnn`` (:mod:`.cnn`), the pixel crowd's shared convolutional trunk
with one head per member, and ``actor-critics`` (:mod:`.actor_critics`), one actor and a crowd
of critics for box (continuous) actions. An old name of a kind (:data:`ALIASES`: ``ddpg``, what
runs called ``actor-critics`` before it had that name) is read as the kind it names.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from importlib import import_module
from pathlib import Path
from typing import Any

import torch

from volatility.data.records import RunError

__all__ = ["DecisionModel", "Networks", "register", "model_for", "model_from_meta", "known_kinds",
           "ALIASES", "canonical_kind", "check_space", "format_fault"]

_REGISTRY: dict[str, dict[str, Any]] = {}
_BUILTIN = {"mlp": "volatility.data.models.mlp", "cnn": "volatility.data.models.cnn",
            "actor-critics": "volatility.data.models.actor_critics",
            "recorded": "volatility.data.models.recorded"}
"""Built-in kinds, imported when first asked for."""
ALIASES = {"ddpg": "actor-critics"}
"""Old names of kinds, still read: ``decision_model.kind`` ``ddpg`` (format 2 runs written before
the kind was named for what it is rather than for one algorithm that writes it)."""


class DecisionModel:
    """What every decision model offers (a base class; kinds override what they support).

    ``values`` is the general evaluation every kind has; ``grid_values`` and ``slice_changes``
    are fast paths a kind may offer (``fast_grid``, ``fast_slices`` say whether it does).
    Parameters are the run's checkpoint arrays :attr:`parameters` as float32 tensors with one
    leading *network* dimension (updates x members flattened; an array shared by the members,
    :attr:`shared`, repeated for each). :meth:`update_values` takes them as stored instead
    (``[update, member, ...]``, shared arrays ``[update, ...]``), so a model can evaluate what
    the members share once per update.
    """

    kind: str = ""
    parameters: tuple[str, ...] = ()
    """The checkpoint arrays (``checkpoints.zarr``) the model reads, in its order."""
    actions: tuple[float, ...] = ()
    """The discrete action values (``action_space.values``)."""
    state_variables: tuple[str, ...] = ()
    shared: tuple[str, ...] = ()
    """The arrays of :attr:`parameters` without a ``member`` dimension (shared by the members)."""
    fast_grid: bool = False
    """Whether :meth:`grid_values` is offered (a fast path over regular 2-D grids)."""
    fast_slices: bool = False
    """Whether :meth:`slice_changes` is offered (fused decision changes over many slices)."""
    space: str = ""
    """The ``action_space.kind`` of run.json this model reads (:func:`check_space`)."""
    feature_maps: bool = False
    """Whether the model has convolutional feature maps to draw (its networks' ``features``;
    ``volatility features``)."""

    def values(self, params: Sequence[torch.Tensor], states: torch.Tensor) -> torch.Tensor:
        """Values of networks ``[N, ...]`` at states ``[P, S]`` -> ``[N, action, P]`` float32."""
        raise NotImplementedError(f"decision model {self.kind!r} does not evaluate states")

    def update_values(self, params: Sequence[torch.Tensor], states: torch.Tensor
                      ) -> torch.Tensor:
        """Values of a chunk of updates at states ``[P, S]`` -> ``[U, M, action, P]``.

        ``params`` as :meth:`volatility.data.runs.Run.parameters` ``(broadcast=False)`` gives
        them: ``[U, M, ...]``, the :attr:`shared` arrays ``[U, ...]``. This default repeats the
        shared arrays for every member and calls :meth:`values`.
        """
        shared = set(self.shared)
        names = list(self.parameters) or [""] * len(params)
        own = [p for n, p in zip(names, params) if n not in shared]
        n_updates, members = own[0].shape[:2]
        flat = [(p.unsqueeze(1).expand(n_updates, members, *p.shape[1:]) if n in shared else p)
                .reshape(n_updates * members, *p.shape[(1 if n in shared else 2):])
                for n, p in zip(names, params)]
        q = self.values(flat, states)
        return q.view(n_updates, members, *q.shape[1:])

    def networks(self, params: Sequence[torch.Tensor], update: int = -1, step: int = -1) -> Any:
        """One checkpoint's networks, callable on states (``params`` of one update, as stored,
        without the update dimension); kinds that offer it override this."""
        raise NotImplementedError(f"decision model {self.kind!r} has no networks to call")

    def grid_values(self, params: Sequence[torch.Tensor], grid: Any, out: torch.Tensor) -> None:
        """Values over a :class:`~volatility.data.grid.StateGrid` into ``out [N, A, n2, n1]``
        (only where :attr:`fast_grid`)."""
        raise NotImplementedError(f"decision model {self.kind!r} has no fast grid path")

    def slice_changes(self, params: Sequence[torch.Tensor], grid: Any, fixed: Any,
                      fixed_names: Sequence[str], previous: Any, counts: Any) -> None:
        """Add a chunk of updates' ensemble-decision changes over slices to ``counts``
        (only where :attr:`fast_slices`)."""
        raise NotImplementedError(f"decision model {self.kind!r} has no fast slice path")

    def hidden_width(self) -> int:
        """The widest intermediate of the general path per state and action (for memory
        estimates; 0 where the fast grid path is taken)."""
        return 0


def register(kind: str) -> Callable[[type], type]:
    """A class decorator: the class is the decision model of ``kind`` (it has ``from_meta``)
    for runs of its :attr:`DecisionModel.space`; one kind may have a class per space."""

    def add(cls: type) -> type:
        _REGISTRY.setdefault(kind, {})[getattr(cls, "space", "")] = cls
        cls.kind = kind
        return cls

    return add


class Networks:
    """One checkpoint's networks (the base of each kind's :meth:`DecisionModel.networks`): the
    model, the arrays as stored (float32, no update dimension), the update and training step."""

    def __init__(self, model: DecisionModel, params: Sequence[Any], update: int = -1,
                 step: int = -1):
        self.model = self.spec = model
        self.params = [torch.as_tensor(p, dtype=torch.float32) for p in params]
        self.update, self.step = update, step

    @property
    def members(self) -> int:
        """The ensemble size (the leading dimension of an array that is not shared)."""
        own = (p for n, p in zip(self.model.parameters, self.params) if n not in self.model.shared)
        return int(next(own).shape[0])

    def __repr__(self) -> str:
        shape = getattr(self, "_shape", lambda: "")()
        return (f"{type(self).__name__}(update={self.update}, step={self.step}, "
                f"members={self.members}, {shape})")


def format_fault(where: Path | str, kind: str | None = None) -> Callable[[str], RunError]:
    """``bad(problem)``: the one-line :class:`RunError` of a run.json ``decision_model`` (of
    ``kind``, named in the pointer to the format) that breaks the format."""
    section = "'decision_model'" + (f", kind {kind}" if kind else "")
    return lambda problem: RunError(f"{where}: run.json 'decision_model' {problem} (see "
                                    f"docs/run-format.md, {section}); fix the writer or the file")


def check_space(model: Any, meta: dict[str, Any], where: Path | str) -> dict[str, Any]:
    """The run's ``action_space``; refused, in one :class:`RunError`, unless of the kind the
    decision model class ``model`` reads (its :attr:`DecisionModel.space`)."""
    space = meta.get("action_space") or {}
    if space.get("kind") != model.space:
        raise RunError(f"{where}: the {model.kind} decision model needs a {model.space} "
                       f"action_space, got kind {space.get('kind')!r}; analyse the run with the "
                       "program that wrote it")
    return space


def known_kinds() -> tuple[str, ...]:
    """Every decision-model kind this reader knows (built-in and registered; old names in
    :data:`ALIASES` are read too)."""
    return tuple(sorted(set(_BUILTIN) | set(_REGISTRY)))


def canonical_kind(kind: str) -> str:
    """The kind ``kind`` names: itself, or the kind an old name in :data:`ALIASES` stands for."""
    return ALIASES.get(kind, kind)


def _model_class(kind: str) -> Any:
    kind = canonical_kind(kind)
    if kind not in _REGISTRY and kind in _BUILTIN:
        import_module(_BUILTIN[kind])
    return _REGISTRY.get(kind)  # {space: class}


def model_from_meta(meta: dict[str, Any], where: Path | str) -> DecisionModel:
    """The decision model of a version-2 ``run.json`` (``where`` names it in messages).

    An unknown kind is a one-line :class:`RunError` naming the kind and the kinds known.
    """
    model = meta.get("decision_model") if isinstance(meta, dict) else None
    kind = model.get("kind") if isinstance(model, dict) else None
    variants = _model_class(kind) if isinstance(kind, str) else None
    if not variants:
        raise RunError(f"{where}: run.json decision_model kind {kind!r} is unknown; this "
                       f"reader knows {', '.join(map(repr, known_kinds()))}: upgrade "
                       "crowd-volatility, or analyse the run with the program that wrote it")
    space = meta.get("action_space")
    space = space.get("kind") if isinstance(space, dict) else None
    # the kind's class for the run's actions; else its first, whose from_meta names the mismatch
    cls = variants.get(space) if isinstance(space, str) else None
    return (cls or next(iter(variants.values()))).from_meta(meta, where)


def model_for(run: Any) -> DecisionModel:
    """The decision model of an opened run (:attr:`volatility.data.runs.Run.decision_model`)."""
    return run.decision_model
