"""``StateTransform``: a transform of the sensed state, applied the same way everywhere.

TorchRL calls a transform's ``_call`` on every step, nothing on reset unless ``_reset`` is
overridden, and ``forward`` (not ``_call``) on replay-buffer samples. A state transform
(attack, detector, recovery) must act in all three places alike, so subclasses implement
one method, :meth:`apply`, and this class routes the three calls to it.
"""

from __future__ import annotations

from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform
from torchrl.envs.transforms.utils import _set_missing_tolerance

from mdrc_rl import keys


class StateTransform(Transform):
    """Routes step, reset and direct calls to :meth:`apply`."""

    def apply(self, td: TensorDictBase) -> TensorDictBase:  # pragma: no cover - abstract
        """Transform the state in ``td`` (any leading batch dims) and return it."""
        raise NotImplementedError

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self.apply(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        with _set_missing_tolerance(self, True):
            return self._call(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Apply to a TensorDict directly (replay-buffer samples): its state and its ``next``."""
        tensordict = self.apply(tensordict)
        nxt = tensordict.get(keys.NEXT, None)
        if isinstance(nxt, TensorDictBase) and nxt.get(keys.OBSERVATION, None) is not None:
            tensordict.set(keys.NEXT, self.apply(nxt))
        return tensordict


class StatefulStateTransform(StateTransform):
    """A state transform with per-episode state (a recovery's history).

    Inside an env the state is cleared on reset and updated on every step; direct calls
    (replay-buffer samples, an attacker querying defense + controller) read it and never
    change it. Subclasses implement :meth:`clear_state` and :meth:`recover`.
    """

    def clear_state(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def recover(self, td: TensorDictBase, update: bool) -> TensorDictBase:  # pragma: no cover
        """Transform ``td``; with ``update``, advance the per-episode state."""
        raise NotImplementedError

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self.clear_state()
        return super()._reset(tensordict, tensordict_reset)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self.recover(next_tensordict, update=True)

    def apply(self, td: TensorDictBase) -> TensorDictBase:
        return self.recover(td, update=False)
