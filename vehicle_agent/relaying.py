"""A vehicle's side of the rounds within the sample: its news, what it passes on, its filters.

With ``[network] rounds = r > 1`` a step is ``r`` rounds (:mod:`platoon.core.relay`). In the
first the vehicle sends its own measurement, signed, and what it learned in the last round of
the step before; in each later one what it learned in the round before. A round message is
checked as it comes (:meth:`Relaying.check`): news no newer than what the vehicle holds is
passed over, and every other piece must carry its vehicle's signature, else the whole message
is refused (an honest relay passes on only news that passed this check). At the end of the
step the vehicle's filters estimate every vehicle. Pure bookkeeping beside the agent's loop: it
sends and publishes what this hands it.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from platoon.core.config import Config
from platoon.core.relay import REJOIN_STD, RelayFilter
from platoon.deploy.news import NewsKeys
from platoon.deploy.wire import NewsItem, RoundMessage

__all__ = ["Relaying"]


class Relaying:
    """Vehicle ``vehicle``'s news and filters.

    Parameters
    ----------
    config : Config
        The run's config (the model, the fleet, the start's spread).
    vehicle : int
    keys : NewsKeys or None
        Its key to sign its news with and everyone's to check theirs (None on an open bus:
        nothing is signed or checked).
    prior : (3 n,) array
        The formation the fleet starts from.
    """

    def __init__(self, config: Config, vehicle: int, keys: NewsKeys | None, prior: np.ndarray) -> None:
        self.config, self.vehicle, self.keys, self.prior = config, vehicle, keys, prior
        self.filters = self._filters(config.initial.std, 0)
        self.rejoined = False  # its filters started from nothing (a rejoin), not from the formation
        self.learned: list[NewsItem] = []  # in the last round, to pass on in the next
        self._held: dict[tuple[int, int], NewsItem] = {}  # (vehicle, step) -> news held, checked

    def _filters(self, spread: Sequence[float], start: int) -> RelayFilter:
        c = self.config
        return RelayFilter(
            c.model, c.inputs.variance, c.noise_variance, c.network.vehicles, self.prior, spread, start
        )

    def rejoin(self, k: int) -> None:
        """Start again at step ``k`` knowing nothing of anyone (a rejoin, a vehicle left behind)."""
        self.filters = self._filters(REJOIN_STD, k - 1)
        self.rejoined, self.learned = True, []
        self._held.clear()

    def own(self, k: int, y: float) -> None:
        """Its own measurement of step ``k``, signed: news to pass on in the first round."""
        item = NewsItem(self.vehicle, k, y) if self.keys is None else self.keys.sign(self.vehicle, k, y)
        self._take([item])

    def check(self, message: RoundMessage) -> str | None:
        """Why ``message`` is refused (news its vehicle did not sign), or None: it may be taken."""
        known, slots = self.filters.known, self.filters.slots
        for item in message.news:
            slot = slots.get(item.vehicle)
            if slot is None:
                return f"news of vehicle {item.vehicle}, not of the fleet"
            if item.k <= known[slot] or self._held.get((item.vehicle, item.k)) == item:
                continue  # old news, or a copy of what was checked: passed over or taken as it is
            if self.keys is not None and not self.keys.verify(item):
                return f"vehicle {item.vehicle}'s news of step {item.k} is not what it signed"
            self._held[(item.vehicle, item.k)] = item
        return None

    def take(self, messages: Iterable[RoundMessage]) -> None:
        """One round's messages (each checked as it came): what is new is passed on next round."""
        self._take(item for message in messages for item in message.news)

    def _take(self, news: Iterable[NewsItem]) -> None:
        items = {(item.vehicle, item.k): item for item in news}
        fresh = self.filters.hear((item.vehicle, item.k, item.y) for item in items.values())
        self.learned += [items[(vehicle, k)] for vehicle, k, _ in fresh]

    def message(self, k: int, round_: int) -> RoundMessage:
        """Round ``round_`` of step ``k``: what it learned since it last sent."""
        message = RoundMessage(k, round_, self.vehicle, tuple(self.learned))
        self.learned = []
        return message

    def estimate(self, k: int, vehicles: Sequence[int]) -> tuple[np.ndarray, tuple[int, ...]]:
        """Its estimate of ``vehicles`` after step ``k``, and those of them it has only guessed."""
        self._held = {key: item for key, item in self._held.items() if key[1] > k - _HELD_STEPS}
        placed = self.filters.guessed(vehicles) if self.rejoined else ()
        return self.filters.estimate(k, vehicles), placed


#: Checked news is held this many steps (a copy of it is not checked again).
_HELD_STEPS = 4
