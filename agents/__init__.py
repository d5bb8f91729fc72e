"""Pilots of the learner drone: the DQN family and the scripted pilots.

Learning side (gymnasium API only, never the simulator):
- ``agents.networks``: the JNN (plain / dueling head), ``build_jnn(obs_space, act_space, cfg)``.
- ``agents.replay``: preallocated uniform and prioritized memories with a demonstration
  partition and n-step returns.
- ``agents.dqn``: ``DQNAgent`` (DQN/DDQN/DQfD losses, target updates, frozen layers),
  ``EpsilonSchedule``, ``pretrain``.
- ``agents.transfer``: weights with frozen layers, filtered replay memories, recorded episodes.
- ``agents.train``: ``train``, ``evaluate``, ``load_agent``, ``main_train``, ``main_evaluate``.
- ``agents.testing``: a synthetic grid-chase env with the project's spaces, for tests.
"""
