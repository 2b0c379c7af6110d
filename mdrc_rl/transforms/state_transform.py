"""``StateTransform``: a transform of the sensed state, applied the same way everywhere.

TorchRL calls a transform's ``_call`` on every step, ``_reset`` on reset and ``forward``
(not ``_call``) on replay-buffer samples. A state transform (attack, detector, recovery)
must act in all three places alike, so subclasses implement one method,
:meth:`StateTransform.transform_state`, and this class routes the three calls to it after
one input check (:meth:`StateTransform.check_observation`).

Keys. ``in_keys`` lists every key a transform reads (class attribute ``reads``) and
``out_keys`` every key it writes (``writes``). TorchRL only uses them here to check that
the keys written are in the specs; ``_call`` and ``forward`` are ours, so declaring a key
read changes no spec.

Per-episode state. A transform that remembers something within an episode (a recovery's
history, the intersections that failed) keeps it in ``self._episode``: a dict of tensors
whose leading dims are the env's batch dims, None before the first observation. Inside an
env, :meth:`StateTransform.advance` updates it on every step and a reset clears it; a
partial reset of a batched env (TorchRL's ``"_reset"`` mask) clears only the rows of the
sub-envs being reset. Direct calls read it and never change it.

Examples:
    >>> from torchrl.envs import Compose, TransformedEnv
    >>> from mdrc_rl.testing import MockSignalEnv
    >>> from mdrc_rl.transforms import GaussianNoiseAttack, LastValueHold
    >>> env = TransformedEnv(MockSignalEnv(), Compose(GaussianNoiseAttack(1.0, seed=0), LastValueHold()))
    >>> _ = env.apply(lambda module: None)   # nn.Module.apply still visits every module
    >>> env.transform[1].in_keys[:2]
    [('agents', 'observation'), ('agents', 'sensor_mask')]
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.transforms import Transform
from torchrl.envs.transforms.utils import _set_missing_tolerance

from mdrc_rl import keys
from mdrc_rl.layout import N_CHANNELS


def reset_rows(tensordict: TensorDictBase | None, batch_size: torch.Size) -> torch.Tensor | None:
    """bool ``batch_size``: the sub-envs a partial reset resets; None when it resets all."""
    if tensordict is None:
        return None
    masks = [
        value
        for key, value in tensordict.items(include_nested=True, leaves_only=True)
        if (key if isinstance(key, str) else key[-1]) == keys.RESET
    ]
    if not masks:
        return None
    n = len(batch_size)
    rows = torch.zeros(batch_size, dtype=torch.bool, device=masks[0].device)
    for mask in masks:
        rows = rows | mask.reshape(*mask.shape[:n], -1).any(-1)
    return None if bool(rows.all()) else rows


def keep_rows(old: dict | None, new: dict | None, reset: torch.Tensor) -> dict | None:
    """Episode state: ``new`` on the rows being reset, ``old`` on the others."""
    if old is None or new is None or old.keys() != new.keys():
        return new
    merged = {}
    for name, value in new.items():
        if old[name].shape != value.shape or value.shape[: reset.ndim] != reset.shape:
            return new  # another layout: nothing of the old state applies
        mask = reset.to(value.device).reshape(*reset.shape, *(1,) * (value.ndim - reset.ndim))
        merged[name] = torch.where(mask, value, old[name])
    return merged


def fits(stored: torch.Size, shape: torch.Size) -> bool:
    """Whether episode state of shape ``stored`` applies to data of ``shape``.

    It does when ``stored`` is a suffix of ``shape``: the same env, maybe with more leading
    dims in front (a batch of candidate states an attacker queries).

    Examples:
        >>> fits(torch.Size([4, 12]), torch.Size([8, 4, 12])), fits(torch.Size([2, 4]), torch.Size([3, 4]))
        (True, False)
    """
    return len(stored) <= len(shape) and shape[len(shape) - len(stored) :] == stored


def env_features(env) -> tuple[str, ...] | None:
    """Feature names a (transformed) env says it observes, None if it does not say.

    Only a plain attribute of the base env is read (TrafficSignalEnv, MockSignalEnv):
    batched envs forward attribute access to their workers, so they are not asked.
    """
    while isinstance(env, TransformedEnv):
        env = env.base_env
    names = vars(env).get("features") if env is not None else None
    return None if names is None else tuple(names)


def state_and_next(tensordict: TensorDictBase, fn) -> TensorDictBase:
    """``fn`` on ``tensordict``, then on its ``next`` when that holds an observation (a transition's two states)."""
    tensordict = fn(tensordict)
    nxt = tensordict.get(keys.NEXT, None)
    if isinstance(nxt, TensorDictBase) and nxt.get(keys.OBSERVATION, None) is not None:
        tensordict.set(keys.NEXT, fn(nxt))
    return tensordict


def _observed_features(transform) -> tuple[str, ...] | None:
    """The features a transform's input holds: its env's, or those of a Compose on its way there
    that says it hands on fewer (``observes``: :class:`~mdrc_rl.transforms.projection.ModelFeatures`)."""
    container = transform.__dict__.get("_container")
    container = container() if container is not None else None
    while container is not None and not isinstance(container, EnvBase):
        observes = getattr(container, "__dict__", {}).get("observes")
        if observes is not None:
            return tuple(observes)
        ref = container.__dict__.get("_container")
        container = ref() if ref is not None else None
    return env_features(container)


def sensed(td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
    """``(received, trusted)``: the observation with non-finite values at 0, and the sensor
    mask (all True when absent) less every channel with a non-finite reading.

    A non-finite reading is a failed sensor for the decision: every stage of a recovery sees
    it so, whether or not a :class:`~mdrc_rl.transforms.SensorSanityCheck` ran in front.

    Examples:
        >>> from tensordict import TensorDict
        >>> obs = torch.tensor([[[1.0], [float("nan")]] + [[0.0]] * 10])
        >>> received, trusted = sensed(TensorDict({keys.OBSERVATION: obs}, []))
        >>> received[0, 1].item(), trusted[0, :2].tolist()
        (0.0, [True, False])
    """
    received = td.get(keys.OBSERVATION)
    mask = td.get(keys.SENSOR_MASK, None)
    trusted = torch.ones_like(received[..., 0], dtype=torch.bool) if mask is None else mask.bool()
    if not bool(received.isfinite().all()):
        finite = received.isfinite()
        trusted = trusted & finite.all(-1)
        received = torch.where(finite, received, torch.zeros_like(received))
    return received, trusted


def valid_of(td: TensorDictBase, like: torch.Tensor) -> torch.Tensor:
    """The channels that exist (``("agents", "valid")``, all when absent), bool like ``like``."""
    valid = td.get(keys.VALID, None)
    return torch.ones_like(like, dtype=torch.bool) if valid is None else valid.bool()


class StateTransform(Transform):
    """Routes step, reset and direct calls to :meth:`transform_state`, input checked once."""

    #: Every key the transform reads (its ``in_keys``) and writes (its ``out_keys``).
    reads: tuple = (keys.OBSERVATION,)
    writes: tuple = (keys.OBSERVATION,)

    def __init__(self) -> None:
        super().__init__(in_keys=list(self.reads), out_keys=list(self.writes))
        self._episode: dict[str, torch.Tensor] | None = None

    # ------------------------------------------------------------------ to implement
    def transform_state(self, td: TensorDictBase) -> TensorDictBase:  # pragma: no cover
        """Transform the state in ``td`` (any leading batch dims) and return it.

        Called with a checked observation; reads the episode state, never changes it.
        """
        raise NotImplementedError

    def advance(self, td: TensorDictBase) -> TensorDictBase:
        """Inside an env: transform ``td`` and update the episode state (default: none)."""
        return self.transform_state(td)

    def required_features(self) -> tuple[str, ...] | None:
        """Feature names the transform was trained on (None: it works on any features)."""
        return None

    # ------------------------------------------------------------------ input check
    def check_observation(self, td: TensorDictBase) -> bool:
        """Check ``("agents", "observation")``; False if it is missing and that is tolerated.

        Raises:
            KeyError: the observation is missing (outside a reset).
            TypeError: it is not floating point.
            ValueError: its shape is not (…, N, 12, F), F the required features' count.
        """
        observation = td.get(keys.OBSERVATION, None)
        if observation is None:
            if self.missing_tolerance:
                return False
            raise KeyError(f"{type(self).__name__} needs {keys.OBSERVATION} in the TensorDict")
        if not isinstance(observation, torch.Tensor) or not observation.is_floating_point():
            raise TypeError(
                f"{keys.OBSERVATION} must be a floating point tensor, got "
                f"{getattr(observation, 'dtype', type(observation).__name__)}"
            )
        features = self.required_features()
        n = None if features is None else len(features)
        shape = observation.shape
        if len(shape) < 3 or shape[-2] != N_CHANNELS or (n is not None and shape[-1] != n):
            trained = "" if n is None else f" (trained on {n} features: {', '.join(features)})"
            raise ValueError(
                f"{type(self).__name__} expects {keys.OBSERVATION} of shape "
                f"(..., N, {N_CHANNELS}, {'F' if n is None else n}){trained}, got {tuple(shape)}"
            )
        return True

    def check_env_features(self) -> None:
        """Refuse an env whose feature names differ from :meth:`required_features`.

        Only possible inside an env that names its features; a direct call can check the
        feature count (:meth:`check_observation`), not the names.

        Raises:
            ValueError: naming both lists.
        """
        features = self.required_features()
        observed = _observed_features(self) if features is not None else None
        if observed is not None and observed != tuple(features):
            raise ValueError(
                f"{type(self).__name__} was trained on {len(features)} features {list(features)}, "
                f"but the env observes {list(observed)}"
            )

    # ------------------------------------------------------------------ TorchRL entry points
    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        if not self.check_observation(next_tensordict):
            return next_tensordict
        return self.advance(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self.check_env_features()
        rows = reset_rows(tensordict, tensordict_reset.batch_size)
        kept, self._episode = self._episode, None
        with _set_missing_tolerance(self, True):
            tensordict_reset = self._call(tensordict_reset)
        if rows is not None:  # a partial reset: the other sub-envs keep their episode
            self._episode = keep_rows(kept, self._episode, rows)
        return tensordict_reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Apply to a TensorDict directly (replay-buffer samples): its state and its ``next``."""
        if self.check_observation(tensordict):
            tensordict = self.transform_state(tensordict)
        nxt = tensordict.get(keys.NEXT, None)
        if isinstance(nxt, TensorDictBase) and nxt.get(keys.OBSERVATION, None) is not None:
            self.check_observation(nxt)
            tensordict.set(keys.NEXT, self.transform_state(nxt))
        return tensordict


class StatefulStateTransform(StateTransform):
    """A state transform whose every call goes through :meth:`recover` (a recovery).

    Subclasses implement ``recover(td, update)``; ``update`` is True inside an env (advance
    the episode state) and False on direct calls.
    """

    def recover(self, td: TensorDictBase, update: bool) -> TensorDictBase:  # pragma: no cover
        """Transform ``td``; with ``update``, advance the episode state."""
        raise NotImplementedError

    def advance(self, td: TensorDictBase) -> TensorDictBase:
        return self.recover(td, update=True)

    def transform_state(self, td: TensorDictBase) -> TensorDictBase:
        return self.recover(td, update=False)
