"""``ModelFeatures``: a recovery trained on some features, in an env that observes more.

A controller may read a feature the recovery model was not trained on (MaxPressure reads
``raw_pressure``; the shipped models know ``pressure`` and ``running``), so the env observes
the model's features and more. The recovery then runs on the model's features alone, in the
model's order, and writes them back in place; every other feature is **passed through** as
it reached the recovery (after the sanity check: a flagged channel reads 0 there too). None
is derived: ``raw_pressure`` (incoming queue minus the *summed* outgoing queue) does not
follow from ``pressure`` (minus their *mean*) and ``running`` without the outgoing queues, so
a controller that reads a passed-through feature is, for that feature, undefended
(``run_episode`` warns and reports it as ``passed_through``).

``("agents", "observation_received")`` holds every feature as received (what
``decisions_changed`` asks the controller on); the recovery's history keys hold the model's
features only.

Examples:
    >>> import torch
    >>> from mdrc_rl.diffusion import ConditionalDenoiser
    >>> from mdrc_rl.diffusion.recovery import DiffusionRecovery
    >>> from mdrc_rl.testing import MockSignalEnv
    >>> from mdrc_rl.transforms import MDRCDefense
    >>> model = DiffusionRecovery(ConditionalDenoiser(n_features=2, hidden_dim=16), ("pressure", "running"))
    >>> defense = ModelFeatures(MDRCDefense(model, noise_std=1.0), ("pressure", "running", "raw_pressure"), model.features)
    >>> td = MockSignalEnv(n_agents=2).reset()
    >>> td["agents", "observation"] = torch.cat([td["agents", "observation"], torch.full((2, 12, 1), 7.0)], -1)
    >>> out = defense(td)
    >>> out["agents", "observation"].shape, bool((out["agents", "observation"][..., 2] == 7.0).all())
    (torch.Size([2, 12, 3]), True)
"""

from __future__ import annotations

from collections.abc import Sequence

from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import Compose
from torchrl.envs.transforms import Transform

from mdrc_rl import keys
from mdrc_rl.transforms.state_transform import StateTransform, state_and_next


def model_feature_indices(observed: Sequence[str], trained: Sequence[str], defense: str = "the defense") -> list[int]:
    """Where each feature the model was trained on sits among the observed ones.

    Raises:
        ValueError: the env does not observe a feature the model needs (naming what to do).

    Examples:
        >>> model_feature_indices(("pressure", "running", "raw_pressure"), ("pressure", "running"))
        [0, 1]
    """
    missing = [f for f in trained if f not in observed]
    if missing:
        raise ValueError(
            f"{defense} was trained on features {list(trained)}, but the env observes {list(observed)} "
            f"(missing {missing}): observe them too (env.features={list(dict.fromkeys([*observed, *trained]))}) "
            "or give a model trained on the env's features (defense.model=<checkpoint>)"
        )
    return [list(observed).index(f) for f in trained]


class ModelFeatures(Compose):
    """Runs ``recovery`` on the features it was trained on; the others pass through unchanged.

    A ``Compose`` of the one recovery, so that its stages find the env through it; they see
    the env as observing ``trained`` (:attr:`observes`, read by
    :meth:`~mdrc_rl.transforms.state_transform.StateTransform.check_env_features`).

    Args:
        recovery: The recovery transform (an :class:`~mdrc_rl.transforms.MDRCDefense`, ...).
        observed: The env's feature names, in its order.
        trained: The model's feature names (each among ``observed``).

    Raises:
        ValueError: a trained feature the env does not observe, or nothing to pass through.
    """

    def __init__(self, recovery: Transform, observed: Sequence[str], trained: Sequence[str]) -> None:
        observed, trained = tuple(observed), tuple(trained)
        indices = model_feature_indices(observed, trained)
        if observed == trained:
            raise ValueError("ModelFeatures over the very features the model was trained on: use the recovery alone")
        super().__init__(recovery)
        self.observed, self.observes, self.indices = observed, trained, indices
        self.passed_through = tuple(f for f in observed if f not in trained)
        self.in_keys, self.out_keys = list(recovery.in_keys), list(dict.fromkeys([*recovery.out_keys, keys.OBSERVATION_RECEIVED]))

    #: The one input check every state transform makes (``required_features``: the env's).
    check_observation = StateTransform.check_observation

    def required_features(self) -> tuple[str, ...]:
        return self.observed

    @property
    def inner(self) -> Transform:
        """The recovery it runs."""
        return self.transforms[0]

    @property
    def trained(self) -> tuple[str, ...]:
        return self.observes

    def __getattr__(self, name: str):
        try:
            return super().__getattr__(name)
        except AttributeError:
            transforms = self._modules.get("transforms")
            if not transforms:
                raise
            return getattr(transforms[0], name)

    # ------------------------------------------------------------------ projection and back
    def _project(self, td: TensorDictBase) -> TensorDictBase:
        projected = td.clone(False)  # new containers, the same tensors
        projected.set(keys.OBSERVATION, td.get(keys.OBSERVATION)[..., self.indices])
        return projected

    def _restore(self, td: TensorDictBase, projected: TensorDictBase) -> TensorDictBase:
        received = td.get(keys.OBSERVATION)
        for key in self.inner.out_keys:
            if key not in (keys.OBSERVATION, keys.OBSERVATION_RECEIVED) and key in projected.keys(True, True):
                td.set(key, projected.get(key))
        full = received.clone()
        full[..., self.indices] = projected.get(keys.OBSERVATION)
        if keys.OBSERVATION_RECEIVED in projected.keys(True, True):
            td.set(keys.OBSERVATION_RECEIVED, received)
        td.set(keys.OBSERVATION, full)
        return td

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """A direct call (replay samples, an attacker querying the defense): the state, then its ``next``."""
        return state_and_next(tensordict, self._direct)

    def _direct(self, td: TensorDictBase) -> TensorDictBase:
        if not self.check_observation(td):
            return td
        projected = self._project(td)
        chain = getattr(self.inner, "_chain", None)  # an MDRCDefense runs its stages as one direct call
        projected = chain(projected) if chain is not None else self.inner.forward(projected)
        return self._restore(td, projected)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        if next_tensordict.get(keys.OBSERVATION, None) is None:
            return self.inner._call(next_tensordict)
        self.check_observation(next_tensordict)
        return self._restore(next_tensordict, self.inner._call(self._project(next_tensordict)))

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self.check_observation(next_tensordict)
        return self._restore(next_tensordict, self.inner._step(tensordict, self._project(next_tensordict)))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if tensordict_reset.get(keys.OBSERVATION, None) is None:
            return self.inner._reset(tensordict, tensordict_reset)
        self.check_observation(tensordict_reset)
        return self._restore(tensordict_reset, self.inner._reset(tensordict, self._project(tensordict_reset)))

    def _narrowed(self, observation_spec: Composite) -> Composite:
        full = observation_spec[keys.OBSERVATION]
        projected = observation_spec.clone()
        projected[keys.OBSERVATION] = Unbounded(shape=(*full.shape[:-1], len(self.indices)), dtype=full.dtype, device=full.device)
        return projected

    def _widened(self, observation_spec: Composite, projected: Composite) -> Composite:
        """The specs the recovery declared on the model's features, the env's observation kept."""
        full = observation_spec[keys.OBSERVATION]
        for key in projected.keys(True, True):
            if key != keys.OBSERVATION:
                observation_spec[key] = full.clone() if key == keys.OBSERVATION_RECEIVED else projected[key]
        return observation_spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        return self._widened(observation_spec, self.inner.transform_observation_spec(self._narrowed(observation_spec)))

    def transform_output_spec(self, output_spec: Composite) -> Composite:
        output_spec = output_spec.clone()
        projected = output_spec.clone()
        projected["full_observation_spec"] = self._narrowed(output_spec["full_observation_spec"])
        projected = self.inner.transform_output_spec(projected)
        for key in {"full_reward_spec", "full_done_spec"} & set(projected.keys()):
            output_spec[key] = projected[key]
        output_spec["full_observation_spec"] = self._widened(output_spec["full_observation_spec"], projected["full_observation_spec"])
        return output_spec

    def __repr__(self) -> str:
        return f"ModelFeatures({self.inner!r}, trained={list(self.trained)}, passed_through={list(self.passed_through)})"

