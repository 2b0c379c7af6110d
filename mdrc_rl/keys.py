"""Every TensorDict key used by mdrc_rl, in one place.

The env has ``batch_size=()``; per-intersection tensors live in the ``"agents"`` group
with a leading dimension N (number of signalized intersections); ``done`` flags sit at the
root because all intersections end together.

Examples:
    >>> from mdrc_rl import keys
    >>> keys.OBSERVATION
    ('agents', 'observation')
"""

from __future__ import annotations

AGENTS = "agents"

#: Sensor values only, float (N, 12, F). The one thing attacks corrupt and recovery restores.
OBSERVATION = (AGENTS, "observation")
#: The current phase, one-hot over at most 8 phases, (N, 8). Controller state, not a sensor.
PHASE = (AGENTS, "phase")
#: Which of the 12 movement channels exist at each intersection, bool (N, 12).
VALID = (AGENTS, "valid")
#: The true sensor values, written by the first attack in a pipeline.
OBSERVATION_CLEAN = (AGENTS, "observation_clean")
#: Sensor health as the defense sees it, True = trusted, bool (N, 12).
SENSOR_MASK = (AGENTS, "sensor_mask")
#: Ground truth of sensor failures, True = failed, bool (N, 12); written by failure attacks
#: and read by the fault detector, never by a defense.
SENSOR_FAILED = (AGENTS, "sensor_failed")
#: What the sensors delivered before recovery (kept by the recovery transform), (N, 12, F).
OBSERVATION_RECEIVED = (AGENTS, "observation_received")
#: What the sensors delivered before the sanity check, non-finite values at 0 (kept by the
#: check, which may zero impossible readings before the recovery receives them), (N, 12, F).
OBSERVATION_DELIVERED = (AGENTS, "observation_delivered")
#: The recovered states a recovery step was conditioned on, oldest first, (N, H, 12, F).
RECOVERY_HISTORY = (AGENTS, "recovery_history")
#: The channels whose reading a recovery is held to (the trust box's centres: what working
#: sensors delivered, less what a consistency check rejected), bool (N, 12); written by the
#: checks in front of MDRC (:mod:`mdrc_rl.transforms.trust`), read by its projection.
HELD_TO_READING = (AGENTS, "held_to_reading")
#: Where the trust box is centred when the phase test took a phase-aligned pattern out of the reading
#: (:mod:`mdrc_rl.transforms.phase_pattern`): the reading less that pattern, float (N, 12, F); written by the
#: recovery with ``phase_test`` on, read by the trust box and the conservation floor's cap (else the reading).
TRUST_CENTRE = (AGENTS, "trust_centre")
#: The chosen phase per intersection, an index in [0, n_phases), int64 (N,).
ACTION = (AGENTS, "action")
#: Q-values or phase scores per intersection, (N, n_phases).
ACTION_VALUE = (AGENTS, "action_value")
#: Per-intersection reward, (N, 1).
REWARD = (AGENTS, "reward")
#: Per-intersection termination flags, mirrored from the root, (N, 1).
AGENT_DONE = (AGENTS, "done")
AGENT_TERMINATED = (AGENTS, "terminated")
AGENT_TRUNCATED = (AGENTS, "truncated")

#: Road flows (``road_flows=True``), a group with a leading dimension R (roads of the controlled
#: intersections, ``mdrc_rl.envs.flows``): per interval ``entered``, ``left``, ``departed``,
#: ``arrived``, ``teleported_in``, ``teleported_out``, the vehicles ``on`` each road at the
#: decision, and the static ``upstream``, ``downstream``, ``approach``, ``feeders`` and ``lanes``; int64 (R,) each.
ROADS = "roads"
#: The entries of :data:`ROADS` the defense's conservation stages read (``mdrc_rl.transforms.conservation``).
ROAD_ENTERED = (ROADS, "entered")
ROAD_LEFT = (ROADS, "left")
ROAD_ARRIVED = (ROADS, "arrived")
ROAD_UPSTREAM = (ROADS, "upstream")
ROAD_DOWNSTREAM = (ROADS, "downstream")
ROAD_APPROACH = (ROADS, "approach")
ROAD_FEEDERS = (ROADS, "feeders")
ROAD_LANES = (ROADS, "lanes")
#: The vehicles on each approach by the loops' balance, float (N, 4) (W, E, N, S): NaN where an
#: approach has a road without an upstream loop (a border road). Written by ``RoadAnchor``.
ROAD_COUNT = (AGENTS, "road_count")
#: Of those, how many have been on the road for at least the anchor's ``age``, float (N, 4).
ROAD_COUNT_OLD = (AGENTS, "road_count_old")
#: Per approach, the vehicles per lane on the roads each of its movements feeds, summed over its movements, float
#: (N, 4): what the ``pressure`` feature's subtracted mean queue can be at most. NaN where a fed road is suspect.
ROAD_FED = (AGENTS, "road_fed")

DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
#: Simulated seconds since the episode began, int64 scalar.
SIM_TIME = "sim_time"
#: Q-value of the chosen action, (N,), written by TorchRL's QValueModule.
CHOSEN_ACTION_VALUE = (AGENTS, "chosen_action_value")
NEXT = "next"
#: TorchRL's partial-reset mask of a batched env: True for the sub-envs being reset.
RESET = "_reset"
#: Whether exploration replaced the controller's action, bool (N,) (collectors' epsilon).
EXPLORED = (AGENTS, "explored")

# Offline transitions in a city's on-disk buffer (:mod:`mdrc_rl.collectors.buffers`): one row
# per (decision, intersection), so these have no "agents" group; an episode has batch (T, N).
#: The clean sensor values of the intersection at the decision, float (12, F).
BUFFER_STATE = "state"
#: The clean sensor values at the next decision, float (12, F).
BUFFER_NEXT_STATE = (NEXT, "state")
#: The phase in force when the state was observed (the previous action), one-hot (8,).
BUFFER_PHASE = "phase"
#: The phase chosen at the decision (after exploration), int64 ().
BUFFER_ACTION = "action"
#: Whether exploration chose the action, bool ().
BUFFER_EXPLORED = "explored"
#: Which of the 12 channels exist at the intersection, bool (12,).
BUFFER_VALID = "valid"
#: The intersection's index in the env's (sorted) signal order, int64 ().
BUFFER_INTERSECTION = "intersection"
#: The episode's id (from its settings, the same in every run), int64 ().
BUFFER_EPISODE = "episode"
#: The decision's index in its episode, from 0, int64 ().
BUFFER_DECISION = "decision"
#: True on the episode's last decision, bool (1,) (TorchRL's trajectory boundary).
BUFFER_NEXT_DONE = (NEXT, DONE)
#: The city a replay-buffer sample comes from (its buffer's folder name), a string.
BUFFER_CITY = "city"

# Training windows (:mod:`mdrc_rl.collectors.windows`): ``history + window`` consecutive
# decisions of one intersection, cut from a city's buffer; a TensorDict of windows has batch
# (M,) and is what the trainers' replay buffers store and sample.
#: The window's clean states, oldest first, float (L, 12, F) (in a trainer: in model units).
WINDOW_STATES = "states"
#: The phase in force at each of the window's decisions, one-hot (L, 8).
WINDOW_PHASES = "phases"
#: Which of the 12 channels exist at the window's intersection, bool (12,).
WINDOW_VALID = "valid"

# Real controller logs (:mod:`mdrc_rl.data`): one intersection, one row per time bin, batch (T,),
# the "agents" group (T, 1) as in a rollout of a one-intersection env.
#: The start of each bin, seconds since the log's first event, float64 (T,).
BIN_START = "bin_start"
#: Each NEMA phase's (1-8) state at the bin's start, int64 (N, 8): 0 red, 1 green, 2 yellow,
#: 3 red clearance, -1 unknown (``mdrc_rl.data.binning.PhaseState``). A dual-ring controller
#: times two phases at once, so this is not the one-hot :data:`PHASE`.
SIGNAL_STATE = (AGENTS, "signal_state")
