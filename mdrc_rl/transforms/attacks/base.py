"""``ObservationAttack``: the part every attack shares (TorchRL's transform contract).

An attack corrupts the sensor values ``("agents", "observation")`` and nothing else: the
phase, the valid-channel mask and the clock pass through untouched. The first attack in a
pipeline keeps the true values under ``("agents", "observation_clean")``; later ones leave
that copy alone, so it is always the true state.

It applies on reset and on every step inside a ``TransformedEnv``, and, called directly
(``attack(td)``, as a replay buffer does on its samples), to a TensorDict with any leading
batch dims, and to its ``"next"`` entry when there is one.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite

from mdrc_rl import keys
from mdrc_rl.limits import MAX_ATTACK_SCALE
from mdrc_rl.transforms.state_transform import StateTransform


def make_generator(seed: int | None = None, generator: torch.Generator | None = None) -> torch.Generator:
    """A generator from an explicit generator, a seed, or (neither) a fresh random seed."""
    if generator is not None and seed is not None:
        raise ValueError("give either seed or generator, not both")
    if generator is not None:
        if not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator, got {type(generator).__name__}")
        return generator
    gen = torch.Generator()
    if seed is None:
        gen.seed()
    else:
        gen.manual_seed(int(seed))
    return gen


def check_scale(scale) -> float:
    """An attack scale: a number in ``[0, MAX_ATTACK_SCALE]`` (:mod:`mdrc_rl.limits`)."""
    scale = float(scale)
    if not 0 <= scale <= MAX_ATTACK_SCALE:
        raise ValueError(f"attack scale must be a number in [0, {MAX_ATTACK_SCALE:g}] (sensor units), got {scale:g}")
    return scale


def check_policy(policy):
    """The policy an attack queries: anything callable on a TensorDict (a TensorDictModule)."""
    if not callable(policy):
        raise TypeError(f"policy must be a callable TensorDictModule, got {type(policy).__name__}")
    return policy


def valid_channels(td: TensorDictBase, observation: torch.Tensor) -> torch.Tensor:
    """(…, N, 12, 1) float: 1 on channels that exist (all of them when ``valid`` is absent)."""
    valid = td.get(keys.VALID, None)
    if valid is None:
        return torch.ones(*observation.shape[:-1], 1, dtype=observation.dtype, device=observation.device)
    return valid.unsqueeze(-1).to(observation.dtype)


class ObservationAttack(StateTransform):
    """Base of the attacks: keeps the clean copy, applies :meth:`corrupt` everywhere.

    Subclasses implement ``corrupt(td) -> td``, which reads ``("agents", "observation")``
    (any leading batch dims, already checked) and writes the corrupted values back, list
    what else they read and write in ``reads`` / ``writes``, and may extend
    :meth:`transform_observation_spec`.

    Args:
        seed: Seed of the attack's random draws.
        generator: A ``torch.Generator`` to draw from instead of a seed.
    """

    reads = (keys.OBSERVATION, keys.VALID, keys.OBSERVATION_CLEAN)
    writes = (keys.OBSERVATION, keys.OBSERVATION_CLEAN)

    def __init__(self, seed: int | None = None, generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.generator = make_generator(seed, generator)

    # --------------------------------------------------------------- the attack itself
    def corrupt(self, td: TensorDictBase) -> TensorDictBase:  # pragma: no cover - abstract
        raise NotImplementedError

    def transform_state(self, td: TensorDictBase) -> TensorDictBase:
        if td.get(keys.OBSERVATION_CLEAN, None) is None:
            td.set(keys.OBSERVATION_CLEAN, td.get(keys.OBSERVATION).clone())
        return self.corrupt(td)

    def draw(self, kind: str, shape, like: torch.Tensor) -> torch.Tensor:
        """Random numbers from the attack's generator: ``"normal"`` or ``"uniform"`` in [0, 1)."""
        gen_device = self.generator.device
        if kind == "normal":
            out = torch.randn(shape, generator=self.generator, device=gen_device)
        else:
            out = torch.rand(shape, generator=self.generator, device=gen_device)
        return out.to(device=like.device, dtype=like.dtype)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec = observation_spec[keys.OBSERVATION]
        if keys.OBSERVATION_CLEAN not in observation_spec.keys(True, True):
            observation_spec[keys.OBSERVATION_CLEAN] = spec.clone()
        return observation_spec
