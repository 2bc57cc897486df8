"""The loop of one vehicle's process.

Per sample ``k`` the vehicle

1. receives its own position measurement ``y^i_k`` from the plant;
2. settles the network it runs on (below) and sends ``{k, y^i_k, xhat^i_{k-1}}``
   on each of its out-links;
3. waits for the same from each in-neighbour (lockstep: up to ``step_timeout``;
   realtime: up to ``deadline`` after its measurement) but one that has sent a
   later step's already, then proceeds with what arrived, counting every miss;
4. calls :func:`platoon.core.observer.observer_step` and publishes its estimate.

Failures. A vehicle is dead while its liveliness token is absent (a kill is seen
in milliseconds, a hang after the session lease). A link ``j -> i`` is down once
``i`` has missed ``silence_steps`` messages in a row from a live ``j`` (a step run
behind its own clock, the next measurement in already, is not judged: after a
partition or a freeze the neighbours went on without ``i``), and up again once
messages of as many consecutive steps have arrived within their step's deadline
(late ones count, as ``i`` no longer waits for them; a link whose messages all
come after the deadline stays down); ``i`` announces its in-links' state (on its
``announce`` key, which every vehicle follows), in force ``SWITCH_DELAY`` steps
later, and every vehicle takes the receiver's word for its own in-links. On any
change the vehicle switches, from the next sample, to the gain book's scenario for
the survivors (``node-<id>``, ``link-<src>-<dst>``), carrying its estimate over to
the new set of vehicles. A failure set the book lacks is designed on demand, the same way on
every vehicle; until then the vehicle runs its old gains restricted to the
survivors. A rejoining vehicle starts from its neighbours' estimates, and so does
one left behind (its own measurements far ahead, ``silence_steps`` in a row, or
one with a neighbour's message beside it). Until the
first of them arrives, the others may not have seen its token yet, so they do
not send to it: it judges no link by their silence, and waits on no step whose
successor's measurement is in (the platoon went on without it).

Messages it cannot use are counted and logged, never fatal: malformed ones, ones
from a vehicle that is not a neighbour, steps already done or too far ahead,
duplicates. A neighbour's message that comes after its step went ahead without
it is counted as late (``late:<src>``), not logged: on a slow link that is the
weather, not an attack. A stop ends the vehicle's run only once the plant has gone too.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import defaultdict

import numpy as np

from platoon.core.config import Config
from platoon.core.graph import SWITCH_DELAY, scenario_id, surviving_network
from platoon.core.monitor import Isolation, MonitorModel, VehicleMonitor
from platoon.core.observer import LocalObserver, observer_step
from platoon.deploy.news import NewsKeys
from platoon.deploy.transport import SIGNAL_POLL, LivelinessWatch, Node
from platoon.deploy.wire import (
    Alarm,
    Estimate,
    Fault,
    LinkGap,
    LinkMessage,
    Measurement,
    RoundMessage,
    Stop,
    SwitchReason,
    Topology,
    encode,
)
from vehicle_agent.faults import DelayLine, LinkDropper
from vehicle_agent.gain_selection import GainSelection
from vehicle_agent.link_health import LinkHealth
from vehicle_agent.relaying import Relaying
from vehicle_agent.topology import project_estimate, restrict_observer

__all__ = ["STEP_WINDOW", "VehicleAgent"]

log = logging.getLogger("platoon")

#: Messages more than this many steps ahead are refused, so no sender can fill our memory; a
#: neighbour's message up to this many steps behind counts as late, older ones as stale.
STEP_WINDOW = 64


class VehicleAgent:
    """State and loop of one vehicle.

    Parameters
    ----------
    node : Node
        The vehicle's Zenoh presence (publishing, counters).
    config : Config
        The run's config (nominal network, fault settings, design settings).
    book : dict of scenario id -> LocalObserver
        The vehicle's gain file.
    prior : (3n,) array
        The estimate of the whole nominal platoon it starts from.
    watch : LivelinessWatch
        Liveliness of the run's processes.
    wait : float
        Seconds to wait for in-neighbours after its own measurement.
    gaps : bool
        Send a gap marker for a message the emulated network drops (lockstep),
        so the receiver need not wait out its timeout.
    round_wait : float, optional
        With rounds within the sample: seconds each round after the first waits
        for its messages (default: ``wait``).
    news : NewsKeys, optional
        With rounds: the keys its news is signed and the others' checked with
        (None: an open bus, nothing signed).
    monitor : MonitorModel, optional
        What its tests of its in-neighbours expect on the nominal network (None: no tests).
    """

    def __init__(
        self,
        node: Node,
        config: Config,
        book: dict[str, LocalObserver],
        prior: np.ndarray,
        watch: LivelinessWatch,
        wait: float,
        gaps: bool,
        round_wait: float | None = None,
        news: NewsKeys | None = None,
        monitor: MonitorModel | None = None,
    ) -> None:
        self.node, self.config, self.watch, self.wait, self.gaps = node, config, watch, wait, gaps
        self.round_wait = wait if round_wait is None else round_wait
        self.rounds = config.exchanges
        self.vehicle = book["nominal"].vehicle
        self.relaying = Relaying(config, self.vehicle, news, prior) if self.rounds > 1 else None
        settings = config.monitor
        self.monitor = None if monitor is None or not settings.enabled else VehicleMonitor(monitor)
        # Every vehicle hears every alarm and decides alike who is out (its own word about itself aside).
        self.isolation = Isolation(settings.confirm, settings.window, SWITCH_DELAY, settings.readmit_after)
        self._tested_from = 0 if monitor is None else monitor.settle  # no test before: off the design
        self._lie = next((lie for lie in config.faults.lies if lie.vehicle == self.vehicle), None)
        self.local = book["nominal"]
        # The first step's products, now: made in the platoon's first step, by every vehicle at
        # once, they (and numpy's first products in the process) made that step twice as long.
        _ = self.local.full_step_matrices
        self.scenario = "nominal"
        self.xhat = np.asarray(prior, dtype=float)
        self.k = 0  # last completed step
        self._stop_heard = False
        self.nominal = config.network
        self._fleet = frozenset(self.nominal.vehicles)
        self.dead: frozenset[int] = frozenset()
        self.links = LinkHealth(
            self.vehicle, self.nominal.in_neighbors(self.vehicle), config.faults.silence_steps
        )
        self.gains = GainSelection(config, self.vehicle, book)
        self._measurements: dict[int, float] = {}
        # (step, round) -> sender -> its message (round 1 only, without rounds within the sample)
        self._links: dict[tuple[int, int], dict[int, Inbound]] = defaultdict(dict)
        self._dropper = LinkDropper(self.vehicle, config.faults.loss, config.seed, config.faults.delay)
        self._delay_line = DelayLine()
        self._faults: list[Fault] = []  # received, not yet in force
        self._fresh = True  # nothing done yet: initialise from the neighbours if the platoon is running
        self._far_ahead = (0, 0, 0.0)  # (last step, length, last y) of own measurements far ahead
        self._neighbour_far_ahead = 0  # the step of the last in-neighbour's message that far ahead
        self._placed: set[int] = set()  # vehicles whose states in xhat are a formation guess (see _step)
        self._running: tuple[int, float, int] | None = None  # (k, y, round) waiting for its inputs
        self._deadline: float | None = None  # when that round goes ahead with what arrived
        self._late_news: list[RoundMessage] = []  # round messages of the step that came after their round
        # In real time the plant publishes step k at its start + k T, so a step k is not expected
        # to begin before _step_zero + k T, _step_zero being the least (begun - k T) so far.
        self._step_zero = math.inf
        self._deadlines: dict[int, float] = {}  # of the recent steps: was a late message within it?
        self._wakeup = threading.Condition()  # guards all of the above against the Zenoh callbacks
        self._wake_at = 0.0  # when run() will look again by itself
        self._roles_seen: frozenset[str] | None = None
        self._alive_now: frozenset[int] = frozenset()
        self._ready = False  # its readiness token is declared

    # -- receiving ---------------------------------------------------------------------------

    def accept(self, key: str, payload: bytes) -> None:
        """Decode, check and buffer one received message."""
        message = self.node.decode(key, payload)
        match message:
            case None:
                return
            case Stop():
                self._stop_heard = True  # in force once the plant has gone (see stopped)
            case Measurement(k=k, y=y):
                if self._fresh and self.k == 0 and not self._measurements:
                    self.k = k - 1  # joining a running platoon: its first step is ours
                elif self._left_behind(k, y):
                    self._rejoin_at(k)
                if k in self._measurements:
                    self.node.reject(key, "duplicate", f"second measurement for step {k}")
                elif self._in_window(key, k):
                    self._measurements[k] = y
            case LinkMessage(k=k, src=src) | LinkGap(k=k, src=src) | RoundMessage(k=k, src=src):
                if src not in self.nominal.in_neighbors(self.vehicle) or src == self.vehicle:
                    self.node.reject(key, "foreign", f"vehicle {src} is not an in-neighbour")
                elif isinstance(message, LinkMessage) and not self._fleet.issuperset(message.vehicles):
                    self.node.reject(key, "foreign", f"estimate over {message.vehicles}")
                elif isinstance(message, LinkMessage if self.relaying else RoundMessage) or (
                    _round(message) > self.rounds
                ):
                    self.node.reject(key, "unexpected", f"{type(message).__name__} in {self.rounds} round(s)")
                elif isinstance(message, RoundMessage) and (why := self.relaying.check(message)):
                    self.node.reject(key, "forged", why)
                else:
                    if k > self.k + STEP_WINDOW:
                        self._witness_far_ahead(k)  # it may rejoin there, and take the message
                    self._take_link(key, message)
            case Topology(vehicle=receiver, down=down, reason=SwitchReason.ANNOUNCE, k=start):
                self.links.announced(receiver, start, down)  # a receiver speaks for its own in-links
            case Alarm(vehicle=accuser, k=k) if accuser != self.vehicle:
                if self._in_window(key, k, done=self.k - STEP_WINDOW):
                    self.isolation.hear([message])
            case Fault(action="clear", src=vehicle):
                log.warning("vehicle %d: vehicle %d cleared by the operator", self.vehicle, vehicle)
                self.isolation.clear(vehicle)
            case Fault(action="sensor"):
                pass  # the plant's to play
            case Fault():
                self._faults.append(message)  # applied when its step comes (see _send)
            case _:
                self.node.reject(key, "unexpected", type(message).__name__)

    def _take_link(self, key: str, message: Inbound) -> None:
        """Buffer an in-neighbour's message for its step and round, or count it late or refused."""
        k, src, slot = message.k, message.src, (message.k, _round(message))
        running = (self.k + 1, 1) if self._running is None else (self._running[0], self._running[2])
        if self.k - STEP_WINDOW < k and slot < running and not isinstance(message, LinkGap):
            # Too late for its round, which went ahead without it: a deadline miss of the
            # link, counted per sender (the run's summary shows them per link).
            self.node.counts["late"] += 1
            self.node.counts[f"late:{src}"] += 1
            if isinstance(message, RoundMessage) and k == running[0]:
                self._late_news.append(message)  # news for the step that runs: its next round takes it
            # A down link is not waited for, so its messages come after their step even
            # when the link works again: one within the step's deadline counts for its
            # recovery; a link whose messages all miss it (a slow one) stays down.
            if slot[1] == 1 and self.links.is_down(src) and time.monotonic() <= self._deadlines.get(k, 0.0):
                self.links.heard_late(src, k)
        elif self._in_window(key, k):
            if src in self._links[slot]:
                self.node.reject(key, "duplicate", f"second message from {src} for step {k} round {slot[1]}")
            else:
                self._links[slot][src] = message

    @property
    def stopped(self) -> bool:
        """The plant said stop and has finished: no single message, from anyone, ends a vehicle's run."""
        return self._stop_heard and "plant" not in self.watch.roles()

    def _idle(self) -> bool:
        """No step running and none waiting for it."""
        return self._running is None and not self._measurements

    def _left_behind(self, k: int, y: float) -> bool:
        """Count its own measurement ``y`` of step ``k``; True once this vehicle has been left behind.

        That is: with nothing left to do, it received ``silence_steps`` of its own
        measurements in a row, of consecutive steps, all more than ``STEP_WINDOW``
        ahead (a cut held its measurements back and they were lost, so the next
        ones it can hear are far on), or one such measurement and an in-neighbour's
        message of a step less than ``silence_steps`` from it, in either order (see
        :meth:`_witness_far_ahead`): two senders agree where the platoon is, so it
        rejoins at once, before its neighbours take its silence for links down. One
        far-ahead message is refused as ever.
        """
        if k <= self.k + STEP_WINDOW:
            self._far_ahead = (0, 0, 0.0)
            return False
        last, length, _ = self._far_ahead
        self._far_ahead = (k, length + 1 if length and k == last + 1 else 1, y)
        silence = self.config.faults.silence_steps
        witnessed = abs(self._neighbour_far_ahead - k) < silence
        return self._idle() and (self._far_ahead[1] >= silence or witnessed)

    def _witness_far_ahead(self, k: int) -> None:
        """Note an in-neighbour's message of step ``k``, far ahead; rejoin if its own is beside it.

        The measurement and the links come on subscriptions of their own, each with
        its own callback thread, so either may be first.
        """
        self._neighbour_far_ahead = k
        last, _, y = self._far_ahead
        if last and self._idle() and abs(k - last) < self.config.faults.silence_steps:
            self._rejoin_at(last)
            self._measurements[last] = y  # refused when it came, before its witness

    def _rejoin_at(self, k: int) -> None:
        """Start again at step ``k`` as a restarted vehicle would, from the neighbours' estimates."""
        log.warning(
            "vehicle %d: left behind at step %d, its measurements at %d: rejoining", self.vehicle, self.k, k
        )
        self.node.counts["left behind"] += 1
        self.k, self._fresh, self._far_ahead, self._neighbour_far_ahead = k - 1, True, (0, 0, 0.0), 0
        self._links.clear()
        self._deadlines.clear()
        if self.relaying is not None:
            self.relaying.rejoin(k)

    def _in_window(self, key: str, k: int, done: int | None = None) -> bool:
        """Whether step ``k`` is after ``done`` (default: the last step run) and not too far ahead."""
        done = self.k if done is None else done
        if k <= done:
            self.node.reject(key, "stale", f"step {k} is done (now at {self.k})")
            return False
        if k > self.k + STEP_WINDOW:
            self.node.reject(key, "ahead", f"step {k} is more than {STEP_WINDOW} ahead of {self.k}")
            return False
        return True

    # -- topology ----------------------------------------------------------------------------

    def _alive(self) -> frozenset[int]:
        roles = self.watch.roles()
        if roles is not self._roles_seen:  # asked several times a step; changes once in a while
            self._roles_seen = roles
            alive = {v for v in self.nominal.vehicles if f"vehicle-{v}" in roles}
            self._alive_now = frozenset(alive | {self.vehicle})
        return self._alive_now

    def _settle_topology(self, k: int) -> None:
        """Switch to the network of the live vehicles and working links, if it changed."""
        dead = (self._fleet - self._alive()) | (self.isolation.out_at(k) - {self.vehicle})
        down = frozenset(link for link in self.links.down_at(k) if not set(link) & dead)
        wanted = scenario_id(dead, down)
        if wanted == self.scenario and (wanted in self.gains.book or self.relaying is not None):
            return
        heard = self._alive() - {src for src, dst in down if dst == self.vehicle}
        if self.relaying is not None:  # nothing to design: the survivors, and its in-links still up
            survivors = tuple(v for v in self.nominal.vehicles if v not in dead)
            local, reason = (
                restrict_observer(self.gains.book["nominal"], survivors, heard),
                SwitchReason.RELAY,
            )
        else:
            local, reason = self.gains.select(wanted, dead, down, self.local, heard)
        if local is None or (wanted == self.scenario and reason is not SwitchReason.DESIGNED):
            return
        if local.vehicles != self.local.vehicles and self.relaying is None:
            h, D = self.config.platoon.h, self.config.platoon.D
            self.xhat = project_estimate(self.xhat, self.local.vehicles, local.vehicles, h, D)
            # A vehicle back in the estimate (a heal, a rejoin) is only placed in formation: until
            # a neighbour that knows it is heard, the estimate of it is marked as a guess.
            self._placed = (self._placed | set(local.vehicles) - set(self.local.vehicles)) & set(
                local.vehicles
            )
        log.warning("vehicle %d step %d: switching to %s (%s)", self.vehicle, k, wanted, reason)
        self.node.counts["switches"] += 1
        self.local, self.scenario, self.dead = local, wanted, dead
        # The book's networks and those designed on demand are strongly connected (GainSelection
        # designs no other): only gains that do not exist can mean a split, and only then is it
        # looked for, not by all the survivors of a kill in the step after it.
        if reason is SwitchReason.STOPGAP_NO_GAIN:
            network = surviving_network(self.nominal, dead, down)
            if not network.is_strongly_connected():
                log.error(
                    "vehicle %d step %d: the survivors are split: %s", self.vehicle, k, network.unreachable()
                )
        self.node.put(
            self.node.keys.topology(self.vehicle),
            Topology(
                k, self.vehicle, wanted, local.vehicles, tuple(sorted(dead)), tuple(sorted(down)), reason
            ),
        )

    # -- the loop ----------------------------------------------------------------------------

    def on_message(self, key: str, payload: bytes) -> None:
        """Zenoh callback: take one message and run every step it completes.

        Steps run here, on Zenoh's thread, the moment their last input arrives:
        handing each message to another thread would cost a thread wake-up per
        message, more than the message's own work. The lock serialises the
        callbacks of the vehicle's several subscriptions and :meth:`run`.
        """
        with self._wakeup:
            self.accept(key, payload)
            self._advance()
            if self.stopped or (self._deadline is not None and self._deadline < self._wake_at):
                self._wakeup.notify()  # the loop would sleep past the deadline, or must end

    def on_liveliness(self) -> None:
        """Liveliness callback: a process came or went.

        A vanished neighbour is waited for no more, so the step may end now; once
        the whole fleet is alive the vehicle says it is ready; once the plant has
        gone after its stop, the loop must end.
        """
        with self._wakeup:
            self._declare_ready()
            self._advance()
            self._wakeup.notify()

    def run(self, stop: threading.Event) -> None:
        """Until the plant's stop message or a signal, end the steps whose inputs will not come.

        Messages drive the steps (:meth:`on_message`), and so do comings and
        goings (:meth:`on_liveliness`); this loop wakes at the running step's
        deadline, and every :data:`SIGNAL_POLL` seconds to see a signal. (It
        woke every 50 ms to look at the liveliness itself: at 32 vehicles, 5%
        more CPU for the whole platoon.) Between steps it sleeps until the
        next step's deadline can come at the earliest (:meth:`_earliest_deadline`),
        so a step that begins does not wake it to sleep again, and one that
        began sooner than that does (see :meth:`on_message`).
        """
        try:
            with self._wakeup:
                while not (self.stopped or stop.is_set()):
                    self._declare_ready()
                    self._advance()
                    now = time.monotonic()
                    deadline = self._earliest_deadline(now) if self._deadline is None else self._deadline
                    self._wake_at = min(deadline, now + SIGNAL_POLL)
                    self._wakeup.wait(self._wake_at - now)
        finally:
            self.close()

    def close(self) -> None:
        """Send what is still on a delayed link (before the counters go) and shut the designer down."""
        self._delay_line.close()
        self.gains.close()

    def _earliest_deadline(self, now: float) -> float:
        """When the next step's deadline can come at the earliest, no step running: ``max(now,
        its earliest begin) + wait``, its earliest begin by the plant's clock as heard so far.

        A step that begins sooner still (a source of measurements earlier than any before) is
        no harm: it wakes the loop (:meth:`on_message`). Against a plant whose clock runs
        slower than this vehicle's, on another host, this falls ever further behind, and the
        loop wakes twice a step, as it did before.
        """
        return max(now, self._step_zero + (self.k + 1) * self.config.platoon.T) + self.wait

    def _declare_ready(self) -> None:
        """Declare the readiness token once every vehicle of the fleet is seen alive.

        The plant starts once every vehicle is ready, not only alive: tokens reach
        each process in their own time (over several hosts, tens of milliseconds
        apart), and a vehicle that had not yet seen one ran the first step on a
        failure scenario's gains, its messages refused by the vehicle it missed.
        """
        if not self._ready and self._alive() == self._fleet:
            self.node.declare_ready()
            self._ready = True

    def _advance(self) -> None:
        """Start the next step once its measurement is in; end it once its inputs are, or at its deadline."""
        while True:
            if self._running is None:
                if self.stopped or not self._measurements:
                    return
                k = min(self._measurements)
                y = self._measurements.pop(k)
                self._running = (
                    k,
                    y if self._lie is None else self._lie.measured(k, self.config.platoon.T, y),
                    1,
                )
                self._settle_topology(k)
                self._send(k, self._running[1])
                begun = time.monotonic()
                self._deadline = self._deadlines[k] = begun + self.wait
                self._step_zero = min(self._step_zero, begun - k * self.config.platoon.T)
            k, y, round_ = self._running
            behind = bool(self._measurements)  # the next step's measurement is in already
            # A rejoining vehicle that nobody has answered yet may be one the others do not know
            # yet (its first measurements came before its token): once it is behind, the platoon
            # went on without it. Any other vehicle waits: after a partition heals a burst of
            # steps comes at once, and its neighbours' messages for each come too.
            late = (self._fresh and behind) or time.monotonic() >= self._deadline
            if not (self.stopped or self._inputs_in(k, round_) or late):
                return
            if round_ < self.rounds:  # the next round within the sample
                self._next_round(k, round_)
                continue
            self._running = self._deadline = None
            self._step(k, y, judge_links=not behind)

    def _send(self, k: int, y: float) -> None:
        due = [fault for fault in self._faults if fault.k <= k]
        self._faults = [fault for fault in self._faults if fault.k > k]
        for fault in due:
            self._dropper.apply(fault)
        if self.relaying is None:
            told, xhat = y, self.xhat
            if self._lie is not None:  # what a lying vehicle says (the tests' and the benchmark's liar)
                told, xhat = self._lie.told(k, self.config.platoon.T, y, self.xhat, self.local.vehicles)
            message = LinkMessage(
                k, self.vehicle, told, xhat, self.local.vehicles, tuple(sorted(self._placed))
            )
        else:
            if self._fresh and k > 1 and not self.relaying.rejoined:
                self.relaying.rejoin(k)  # a platoon that runs already: it knows nothing of anyone yet
            self.relaying.own(k, y)
            message = self.relaying.message(k, 1)
        self._put_on_links(k, 1, message)

    def _next_round(self, k: int, round_: int) -> None:
        """End round ``round_`` of step ``k`` with what came, and send the next.

        Round ``t``'s deadline is ``round_wait`` past round ``t - 1``'s, by the step's schedule,
        not by when the round before ended: a round that ended early leaves the next the time
        it saved, which its in-neighbours, whose rounds end each at its own time, may need.
        """
        self._take_round(k, round_)
        self._running = (k, self._running[1], round_ + 1)
        self._deadline = self._deadlines[k] + round_ * self.round_wait
        self._put_on_links(k, round_ + 1, self.relaying.message(k, round_ + 1))

    def _take_round(self, k: int, round_: int) -> None:
        """The news of round ``round_``'s messages, and of those that came after their round."""
        received = self._links.get((k, round_), {})
        messages = [m for m in received.values() if isinstance(m, RoundMessage)]
        heard = {message.src for message in messages} | {self.vehicle}
        for j in self._alive().intersection(self.local.in_neighbors) - heard:
            self.node.counts["missed"] += 1  # not heard (a gap: the emulated network dropped it)
            self.node.counts[f"missed:{j}"] += 1
        messages += self._late_news
        self._late_news = []
        self.relaying.take(messages)
        if round_ > 1:  # the first round's stay: the step's links are judged by them
            self._links.pop((k, round_), None)

    def _put_on_links(self, k: int, round_: int, message: LinkMessage | RoundMessage) -> None:
        """Send ``message`` on every out-link to a live vehicle, as the emulated network lets it."""
        alive = self._alive()
        # Every out-link carries the same message: it is encoded once.
        payload = encode(message)
        dropped = []
        for dst in self.nominal.out_neighbors(self.vehicle):
            if dst not in alive:
                continue
            key = self.node.keys.link(self.vehicle, dst)
            if self._dropper.drops(dst):
                dropped.append(key)
            elif delay := self._dropper.delay(dst):
                self._delay_line.send(delay, lambda key=key: self.node.put_payload(key, payload))
            else:
                self.node.put_payload(key, payload)
        if dropped:
            self.node.counts["dropped"] += len(dropped)
            if self.gaps:
                self.node.put_on_each(dropped, LinkGap(k, self.vehicle, round_))

    def _inputs_in(self, k: int, round_: int = 1) -> bool:
        """Whether every live in-neighbour's message for round ``round_`` of step ``k`` has
        arrived, or never will.

        A neighbour whose message for a later step (or round) is in has gone past
        without sending it (a link delivers in order): it counted this vehicle dead
        then, as across a partition whose held-back steps come in a burst at the heal.
        """
        expected = self._alive().intersection(self.local.in_neighbors) - {self.vehicle}
        awaited = expected - self._links[(k, round_)].keys()
        return not awaited or awaited <= self._gone_past(k, round_)  # (the usual case needs no search)

    def _gone_past(self, k: int, round_: int = 1) -> set[int]:
        """The in-neighbours whose message of a round after ``(k, round_)`` is in (:meth:`_inputs_in`)."""
        return {j for later, messages in self._links.items() if later > (k, round_) for j in messages}

    def _step(self, k: int, y: float, judge_links: bool) -> None:
        """Run step ``k`` on what arrived; ``judge_links``: count its silent in-links.

        A step run behind the vehicle's own clock (a burst after a partition, a
        thaw) says little of its links: the neighbours went on without this
        vehicle, and the silence is theirs about steps long gone.
        """
        received = self._links.pop((k, 1), {})  # the step's first round: what the links are judged by
        if self.relaying is not None:
            self._take_round(k, self.rounds)
            self._estimate_from_news(k, received)
        else:
            self._estimate(k, y, received)
        # The bookkeeping waits until the estimate is out: the plant waits for it.
        if judge_links and not self._fresh:  # nobody may know a vehicle nobody has answered yet
            self._watch_links(k, received)
        for old in [s for s in self._links if s[0] <= k]:
            del self._links[old]
        for old in [s for s in self._measurements if s <= k]:
            del self._measurements[old]
        for old in [s for s in self._deadlines if s <= k - STEP_WINDOW]:
            del self._deadlines[old]
        self.links.forget_superseded(k + 1)  # the next step is the first to ask which links are down

    def _estimate_from_news(self, k: int, received: dict[int, Inbound]) -> None:
        """The relay filters' estimate after the step's last round (rounds within the sample)."""
        if self._fresh:  # (re)joining a running platoon: known to the others once one has answered
            self._fresh = k > 1 and not any(isinstance(m, RoundMessage) for m in received.values())
        self.xhat, placed = self.relaying.estimate(k, self.local.vehicles)
        self._publish(k, placed)

    def _publish(self, k: int, placed: tuple[int, ...]) -> None:
        self.k = k
        self.node.counts["estimated"] += 1  # also the steps no logger hears (a host cut off)
        self.node.put(
            self.node.keys.est(self.vehicle),
            Estimate(k, self.vehicle, self.local.vehicles, self.xhat, placed),
        )

    def _estimate(self, k: int, y: float, received: dict[int, Inbound]) -> None:
        """The paper's step: consensus on the in-neighbours' estimates, innovation by their measurements."""
        if self._fresh:  # joining a running platoon: wait for a neighbour's estimate to start from
            self._fresh = k > 1 and not self._initialise_from(received, y)
        # One row per in-neighbour, in summation order; a neighbour not heard (or whose estimate
        # does not cover our vehicles) keeps a placeholder row that observer_step ignores.
        rows, ys, missed, guesses = [], [], [], []  # guesses: per row, the vehicles it only placed
        for j in self.local.in_neighbors:
            message = received.get(j)
            if j == self.vehicle:
                rows.append(self.xhat)
                ys.append(y)
                guesses.append(frozenset(self._placed))
            elif isinstance(message, LinkMessage) and set(self.local.vehicles) <= set(message.vehicles):
                same = message.vehicles == self.local.vehicles
                rows.append(message.xhat if same else self._project(message))  # over more vehicles
                ys.append(message.y)
                guesses.append(frozenset(message.placed))
            else:
                rows.append(self.xhat)
                ys.append(0.0)
                missed.append(j)
                guesses.append(frozenset())
        self._test(k, rows, ys, off_design=bool(missed) or any(guesses) or self._fresh)
        arrived = None
        if missed:
            self.node.counts["missed"] += len(missed)
            for j in missed:
                self.node.counts[f"missed:{j}"] += 1
            arrived = np.array([j not in missed for j in self.local.in_neighbors])
        trusted = None
        if any(guesses):
            trusted = np.array([[v not in guessed for v in self.local.vehicles] for guessed in guesses])
            # A vehicle is known again once a neighbour that knows it was heard: its consensus
            # was over those neighbours' estimates alone.
            self._placed -= {
                v
                for j, guessed in zip(self.local.in_neighbors, guesses, strict=True)
                if j != self.vehicle and j not in missed
                for v in self._placed - guessed
            }
        self.xhat = observer_step(self.local, np.array(rows), np.array(ys), arrived, trusted)
        self._publish(k, tuple(sorted(self._placed)))

    def _test(self, k: int, rows: list[np.ndarray], ys: list[float], off_design: bool) -> None:
        """Test step ``k``'s in-neighbours' messages, and publish the alarms (every vehicle weighs them).

        Only on the nominal network and on steps as designed: a step with a neighbour missing, a
        guess in the estimate or a switch starts the design's transient again, in which no test runs.
        """
        if self.monitor is None:
            return
        if off_design or self.scenario != "nominal":
            self._tested_from = k + self.monitor.model.settle
            self.monitor.forget()
            return
        if k < self._tested_from:
            return
        senders = [self.local.in_neighbors.index(j) for j in self.monitor.model.senders]
        stacked = np.array(rows)
        predicted = self.local.position_predictor @ stacked.ravel()
        alarms = self.monitor.test(k, predicted[senders], np.array(ys)[senders], stacked[senders], self.xhat)
        for alarm in alarms:
            self.node.counts[f"alarms:{alarm.suspect}"] += 1
            self.node.put(self.node.keys.alarm(self.vehicle), alarm)
            log.warning(
                "vehicle %d step %d: vehicle %d's %s is off (%s %.3g > %.3g, about %d)",
                self.vehicle, k, alarm.suspect, alarm.test, alarm.test, alarm.statistic, alarm.threshold,
                alarm.target,
            )  # fmt: skip
        self.isolation.hear(alarms)

    def _project(self, message: LinkMessage) -> np.ndarray:
        """A neighbour's estimate carried over to this vehicle's current set of vehicles."""
        return project_estimate(
            message.xhat, message.vehicles, self.local.vehicles, self.config.platoon.h, self.config.platoon.D
        )

    def _initialise_from(self, received: dict[int, Inbound], y: float) -> bool:
        """A vehicle that (re)joins a running platoon starts from its neighbours' mean estimate.

        Returns False while no neighbour's estimate has arrived yet.
        """
        theirs = [self._project(m) for m in received.values() if isinstance(m, LinkMessage)]
        if not theirs:
            return False
        self.xhat = np.mean(theirs, axis=0)
        self.xhat[3 * self.local.vehicles.index(self.vehicle)] = y  # its own position it knows best
        log.warning(
            "vehicle %d joined at step %s from %d neighbours' estimates", self.vehicle, self.k, len(theirs)
        )
        self.node.counts["rejoined"] += 1
        return True

    def _watch_links(self, k: int, received: dict[int, Inbound]) -> None:
        """Judge the in-links by step ``k``'s messages; announce a change (in force two steps on).

        A neighbour that sent nothing for ``k`` but a later step's message went
        past ``k`` counting this vehicle dead (a partition, a freeze), which says
        nothing of the link, so it is not judged by ``k``.
        """
        heard = {j for j, message in received.items() if not isinstance(message, LinkGap)}
        gone_past = self._gone_past(k) - received.keys()  # the later steps are still buffered
        change = self.links.after_step(k, self._alive() - gone_past, heard)
        if change is None:
            return
        start, mine = change
        wanted = scenario_id(self.dead, self.links.down_at(start))
        announcement = Topology(
            start,
            self.vehicle,
            wanted,
            self.local.vehicles,
            tuple(sorted(self.dead)),
            tuple(sorted(mine)),
            SwitchReason.ANNOUNCE,
        )
        self.node.put(self.node.keys.announcement(self.vehicle), announcement)


#: What comes on an in-link.
Inbound = LinkMessage | LinkGap | RoundMessage


def _round(message: Inbound) -> int:
    """The round of the step a link message is of (1 for the paper's one exchange a sample)."""
    return 1 if isinstance(message, LinkMessage) else message.round
