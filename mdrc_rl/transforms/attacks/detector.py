"""``FaultDetector``: the sensor-health monitor upstream of the defense.

The failure attacks write the truth (``("agents", "sensor_failed")``); the detector turns it
into what the defense is told (``("agents", "sensor_mask")``, True = trusted) with a given
recall (share of failed channels it flags) and precision (share of flagged channels that
really failed). It never changes the observation: a failed channel it misses stays
zero-filled and is handed to the defense as trusted.

False alarms fall on healthy existing channels of the same observation, as many as the
precision implies for the failures it detects (``recall * failed * (1 - p) / p`` expected),
so an observation with no failures gets no alarms.

Examples:
    >>> from mdrc_rl.testing import MockSignalEnv
    >>> from torchrl.envs import Compose, TransformedEnv
    >>> from mdrc_rl.transforms.attacks import SensorFailureAttack
    >>> env = TransformedEnv(MockSignalEnv(n_agents=2),
    ...                      Compose(SensorFailureAttack(("W",)), FaultDetector(recall=0.0)))
    >>> td = env.reset()
    >>> bool(td["agents", "sensor_failed"][1, 0]), bool(td["agents", "sensor_mask"][1, 0])
    (True, True)
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Composite

from mdrc_rl import keys
from mdrc_rl.layout import N_CHANNELS
from mdrc_rl.transforms.attacks.base import make_generator
from mdrc_rl.transforms.state_transform import StateTransform


class FaultDetector(StateTransform):
    """Flags failed channels with a given recall and precision (perfect by default).

    Args:
        recall: Probability that a failed channel is flagged, in [0, 1].
        precision: Expected share of true failures among flagged channels, in (0, 1].
        seed: Seed of the detector's draws.
        generator: A ``torch.Generator`` instead of a seed.
    """

    reads = (keys.OBSERVATION, keys.SENSOR_FAILED, keys.VALID)
    writes = (keys.SENSOR_MASK,)

    def __init__(self, recall: float = 1.0, precision: float = 1.0, seed=None, generator=None):
        super().__init__()
        recall, precision = float(recall), float(precision)
        if not 0.0 <= recall <= 1.0:
            raise ValueError(f"recall must be in [0, 1], got {recall}")
        if not 0.0 < precision <= 1.0:
            raise ValueError(f"precision must be in (0, 1], got {precision}")
        self.recall, self.precision = recall, precision
        self.generator = make_generator(seed, generator)

    def transform_state(self, td: TensorDictBase) -> TensorDictBase:
        failed = td.get(keys.SENSOR_FAILED, None)
        if failed is None:  # no failure attack upstream: nothing failed
            observation = td.get(keys.OBSERVATION)
            failed = torch.zeros(observation.shape[:-1], dtype=torch.bool, device=observation.device)
        failed = failed.bool()
        valid = td.get(keys.VALID, None)
        healthy = ~failed if valid is None else valid.bool() & ~failed
        draw = torch.rand((2, *failed.shape), generator=self.generator).to(failed.device)
        flagged = failed & (draw[0] < self.recall)
        # Expected false alarms per observation (over its N x 12 channels) for the precision.
        n_failed = failed.flatten(-2).sum(-1).float()
        n_healthy = healthy.flatten(-2).sum(-1).clamp(min=1).float()
        expected_false = self.recall * n_failed * (1.0 - self.precision) / self.precision
        p_false = (expected_false / n_healthy).clamp(max=1.0)
        false_alarm = healthy & (draw[1] < p_false[..., None, None])
        td.set(keys.SENSOR_MASK, ~(flagged | false_alarm))
        return td

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = observation_spec[keys.OBSERVATION].shape[:-1]
        observation_spec[keys.SENSOR_MASK] = Binary(n=N_CHANNELS, shape=shape, dtype=torch.bool)
        return observation_spec

    def __repr__(self) -> str:
        return f"FaultDetector(recall={self.recall}, precision={self.precision})"
