"""What every Stable-Baselines3 learner here shares."""

from __future__ import annotations

from typing import Any


def silence_logger(agent: Any) -> None:
    """Give an SB3 agent a logger that writes nowhere, before ``learn``.

    Without a logger of its own, SB3 configures one on every ``learn`` call, and that creates a
    ``/tmp/SB3-<date-time>`` folder each time (hundreds over a test run); progress here is a tqdm bar.
    """
    from stable_baselines3.common.logger import Logger

    agent.set_logger(Logger(folder=None, output_formats=[]))
