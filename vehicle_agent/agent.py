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

When a step and its rounds run, and from what, is :class:`~vehicle_agent.step_clock.StepClock`'s
to say; with rounds within the sample the vehicle relays news instead
(:mod:`vehicle_agent.relaying`); on the nominal network it tests what its in-neighbours send
and weighs everyone's alarms (:mod:`platoon.core.monitor`): a confirmed suspect is treated as dead.

Messages it cannot use are counted and logged, never fatal: malformed ones, ones
from a vehicle that is not a neighbour, steps already done or too far ahead,
duplicates. A neighbour's message that comes after its step went ahead without
it is counted as late (``late:<src>``), not logged: on a slow link that is the
weather, not an attack. A stop ends the vehicle's run only once the plant has gone too.
"""

from __future__ import annotations

import logging
import threading
import time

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
from vehicle_agent.step_clock import STEP_WINDOW, StepClock
from vehicle_agent.topology import project_estimate, restrict_observer

__all__ = ["STEP_WINDOW", "VehicleAgent"]

log = logging.getLogger("platoon")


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
        self._exact_from = 0  # from when the estimate is exactly the design's (_settle_exactness)
        self._lie = next((lie for lie in config.faults.lies if lie.vehicle == self.vehicle), None)
        self.local = book["nominal"]
        # The first step's products, now: made in the platoon's first step, by every vehicle at
        # once, they (and numpy's first products in the process) made that step twice as long.
        _ = self.local.full_step_matrices
        self.scenario = "nominal"
        self.xhat = np.asarray(prior, dtype=float)
        self.clock = StepClock(
            config.platoon.T, wait, self.round_wait, self.rounds, config.faults.silence_steps
        )
        self._stop_heard = False
        self._off_the_road: int | None = None  # the step the SUMO plant took it off the road at
        self.nominal = config.network
        self._fleet = frozenset(self.nominal.vehicles)
        self.dead: frozenset[int] = frozenset()
        self.links = LinkHealth(
            self.vehicle, self.nominal.in_neighbors(self.vehicle), config.faults.silence_steps
        )
        self.gains = GainSelection(config, self.vehicle, book)
        self._dropper = LinkDropper(self.vehicle, config.faults.loss, config.seed, config.faults.delay)
        self._delay_line = DelayLine()
        self._faults: list[Fault] = []  # received, not yet in force
        self._placed: set[int] = set()  # vehicles whose states in xhat are a formation guess (see _step)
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
                if self._off_the_road is not None and k > self._off_the_road:
                    self._back_on_the_road(k)
                refusal, rejoined = self.clock.measurement(k, y)
                if rejoined:
                    self._rejoined()
                if refusal is not None:
                    self.node.reject(key, refusal.reason, refusal.detail)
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
                    self._take_link(key, message)
            case Topology(vehicle=receiver, down=down, reason=SwitchReason.ANNOUNCE, k=start):
                self.links.announced(receiver, start, down)  # a receiver speaks for its own in-links
            case Alarm(vehicle=accuser, k=k) if accuser != self.vehicle:
                if abs(k - self.clock.k) <= STEP_WINDOW:  # (Isolation drops those weighed already)
                    self.isolation.hear([message])
                else:
                    self.node.reject(key, "stale" if k < self.clock.k else "ahead", f"an alarm of step {k}")
            case Fault(action="clear", src=vehicle):
                log.warning("vehicle %d: vehicle %d cleared by the operator", self.vehicle, vehicle)
                self.isolation.clear(vehicle)
            case Fault(action="sensor" | "enter"):
                pass  # the plant's to play; measured again, a vehicle is on the road again
            case Fault(action="leave", src=vehicle, k=k):
                if vehicle == self.vehicle:  # (only the plant and the operator may put faults)
                    log.warning(
                        "vehicle %d: off the road at step %d: out of the platoon until measured again",
                        self.vehicle,
                        k,
                    )
                    self._off_the_road = k
                    self.node.withdraw()  # to the others a node failure
            case Fault():
                self._faults.append(message)  # applied when its step comes (see _send)
            case _:
                self.node.reject(key, "unexpected", type(message).__name__)

    def _take_link(self, key: str, message: Inbound) -> None:
        """Give an in-neighbour's message to the clock, or count it late or refused."""
        refusal, became = self.clock.link(message, _round(message), isinstance(message, LinkGap))
        if became == "rejoined":
            self._rejoined()
        elif became == "late" and not isinstance(message, LinkGap):
            # Too late for its round, which went ahead without it: a deadline miss of the
            # link, counted per sender (the run's summary shows them per link).
            src, k = message.src, message.k
            self.node.counts["late"] += 1
            self.node.counts[f"late:{src}"] += 1
            # A down link is not waited for, so its messages come after their step even
            # when the link works again: one within the step's deadline counts for its
            # recovery; a link whose messages all miss it (a slow one) stays down.
            on_time = self.clock.within_deadline(k, time.monotonic())
            if _round(message) == 1 and self.links.is_down(src) and on_time:
                self.links.heard_late(src, k)
        elif refusal is not None:
            self.node.reject(key, refusal.reason, refusal.detail)

    @property
    def stopped(self) -> bool:
        """The plant said stop and has finished: no single message from anyone ends a vehicle's run."""
        return self._stop_heard and "plant" not in self.watch.roles()

    def _back_on_the_road(self, k: int) -> None:
        """Measured again at step ``k`` since it left the road: alive to the others, it rejoins there."""
        log.warning("vehicle %d: back on the road at step %d: rejoining", self.vehicle, k)
        self.node.counts["entered"] += 1
        self._off_the_road = None
        self.clock.rejoin_at(k)
        if self.relaying is not None:
            self.relaying.rejoin(k)
        self.node.reappear()

    def _rejoined(self) -> None:
        """The clock found this vehicle left behind: it starts again where its measurements are."""
        k = self.clock.k + 1
        log.warning("vehicle %d: left behind, its measurements at %d: rejoining", self.vehicle, k)
        self.node.counts["left behind"] += 1
        if self.relaying is not None:
            self.relaying.rejoin(k)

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
            deadline = self.clock.deadline
            if self.stopped or (deadline is not None and deadline < self._wake_at):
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
        next step's deadline can come at the earliest (:meth:`StepClock.earliest_deadline`),
        so a step that begins does not wake it to sleep again, and one that
        began sooner than that does (see :meth:`on_message`).
        """
        try:
            with self._wakeup:
                while not (self.stopped or stop.is_set()):
                    self._declare_ready()
                    self._advance()
                    now = time.monotonic()
                    deadline = self.clock.deadline
                    deadline = self.clock.earliest_deadline(now) if deadline is None else deadline
                    self._wake_at = min(deadline, now + SIGNAL_POLL)
                    self._wakeup.wait(self._wake_at - now)
        finally:
            self.close()

    def close(self) -> None:
        """Send what is still on a delayed link (before the counters go) and shut the designer down."""
        self._delay_line.close()
        self.gains.close()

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
        """Start the next step once its measurement is in; end its rounds once their inputs are, or
        at their deadlines (:class:`StepClock` says which)."""
        while True:
            if self.clock.running is None:
                taken = None if self.stopped else self.clock.next_measurement()
                if taken is None:
                    return
                k, y = taken
                if self._lie is not None:  # a lie about its own position is its own observer's too
                    y = self._lie.measured(k, self.config.platoon.T, y)
                self._settle_topology(k)
                self._send(k, y)
                self.clock.begin(k, y, time.monotonic())
            k, _, round_ = self.clock.running
            awaited = self._alive().intersection(self.local.in_neighbors) - {self.vehicle}
            if not self.clock.round_over(awaited, time.monotonic(), self.stopped):
                return
            if self.clock.more_rounds:  # the next round within the sample
                received, late = self.clock.next_round()
                self._take_round(received, late)
                self._put_on_links(k, round_ + 1, self.relaying.message(k, round_ + 1))
                continue
            self._step(*self.clock.end())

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
                k,
                self.vehicle,
                told,
                xhat,
                self.local.vehicles,
                tuple(sorted(self._placed)),
                self._exact_from,
            )
        else:
            if self.clock.fresh and k > 1 and not self.relaying.rejoined:
                self.relaying.rejoin(k)  # a platoon that runs already: it knows nothing of anyone yet
                log.warning("vehicle %d joined at step %d: the relayed news will tell it", self.vehicle, k)
                self.node.counts["rejoined"] += 1
            self.relaying.own(k, y)
            message = self.relaying.message(k, 1)
        self._put_on_links(k, 1, message)

    def _take_round(self, received: dict[int, Inbound], late: list[RoundMessage]) -> None:
        """The news of one round's messages, and of those that came after their round."""
        messages = [m for m in received.values() if isinstance(m, RoundMessage)]
        heard = {message.src for message in messages} | {self.vehicle}
        for j in self._alive().intersection(self.local.in_neighbors) - heard:
            self.node.counts["missed"] += 1  # not heard (a gap: the emulated network dropped it)
            self.node.counts[f"missed:{j}"] += 1
        self.relaying.take(messages + late)

    def _put_on_links(self, k: int, round_: int, message: LinkMessage | RoundMessage) -> None:
        """Send ``message`` on every out-link to a live vehicle, as the emulated network lets it.

        A vehicle this one's estimate leaves out (one it isolated) gets nothing it could use,
        so nothing: in lockstep a gap, so that it need not wait for the message.
        """
        alive = self._alive()
        # Every out-link carries the same message: it is encoded once.
        payload = encode(message)
        dropped, withheld = [], []
        for dst in self.nominal.out_neighbors(self.vehicle):
            if dst not in alive:
                continue
            key = self.node.keys.link(self.vehicle, dst)
            if isinstance(message, LinkMessage) and dst not in message.vehicles:
                withheld.append(key)
            elif self._dropper.drops(dst):
                dropped.append(key)
            elif delay := self._dropper.delay(dst):
                self._delay_line.send(delay, lambda key=key: self.node.put_payload(key, payload))
            else:
                self.node.put_payload(key, payload)
        if dropped:
            self.node.counts["dropped"] += len(dropped)
        if self.gaps and dropped + withheld:
            self.node.put_on_each(dropped + withheld, LinkGap(k, self.vehicle, round_))

    def _step(self, k: int, y: float, first: dict, last: dict, late: list, judge_links: bool) -> None:
        """Run step ``k`` on what arrived (its first and last rounds' messages, by sender, and
        those that came after their round); ``judge_links``: count its silent in-links
        (:meth:`StepClock.end`)."""
        if self.relaying is not None:
            self._take_round(last, late)
            self._estimate_from_news(k, first)
        else:
            self._estimate(k, y, first)
        # The bookkeeping waits until the estimate is out: the plant waits for it.
        if judge_links and not self.clock.fresh:  # nobody may know a vehicle nobody has answered yet
            self._watch_links(k, first)
        self.clock.done(k)
        self.links.forget_superseded(k + 1)  # the next step is the first to ask which links are down

    def _estimate_from_news(self, k: int, received: dict[int, Inbound]) -> None:
        """The relay filters' estimate after the step's last round (rounds within the sample)."""
        if self.clock.fresh:  # (re)joining a running platoon: known to the others once one has answered
            self.clock.fresh = k > 1 and not any(isinstance(m, RoundMessage) for m in received.values())
        self.xhat, placed = self.relaying.estimate(k, self.local.vehicles)
        self._publish(k, placed)

    def _publish(self, k: int, placed: tuple[int, ...]) -> None:
        self.node.counts["estimated"] += 1  # also the steps no logger hears (a host cut off)
        self.node.put(
            self.node.keys.est(self.vehicle),
            Estimate(k, self.vehicle, self.local.vehicles, self.xhat, placed),
        )

    def _estimate(self, k: int, y: float, received: dict[int, Inbound]) -> None:
        """The paper's step: consensus on the in-neighbours' estimates, innovation by their measurements."""
        if self.clock.fresh:  # joining a running platoon: wait for a neighbour's estimate to start from
            self.clock.fresh = k > 1 and not self._initialise_from(received, y)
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
        off_design = bool(missed) or any(guesses) or self.clock.fresh
        self._test(k, rows, ys, off_design, received)
        self._settle_exactness(k, off_design, received)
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

    def _exact_senders(self, k: int, received: dict[int, Inbound]) -> np.ndarray:
        """Per sender the monitor tests, whether its estimate and this vehicle's own are exactly
        the design's (see :meth:`_settle_exactness`): only then may the two be held to the exact
        agreement."""
        return np.array(
            [
                self._exact_from <= k
                and isinstance(message := received.get(j), LinkMessage)
                and message.exact_from <= k
                for j in self.monitor.model.senders
            ]
        )

    def _settle_exactness(self, k: int, off_design: bool, received: dict[int, Inbound]) -> None:
        """The step from which this vehicle's estimate is again exactly what the design makes it.

        News missed (here, or by a neighbour whose estimate was mixed in) moves an estimate off
        the design's, and the consensus carries that on for a while: twice the design's settling
        time here (an exact agreement holds to 1e-6 m, some 1e-5 of a missed innovation). A
        neighbour's claim counts for no more than that from now, so that nobody can lift the
        exact test for longer than one miss would.
        """
        if self.monitor is None:
            return
        settle = 2 * self.monitor.model.settle
        if off_design or self.scenario != "nominal":
            self._exact_from = max(self._exact_from, k + settle)
        for message in received.values():
            if isinstance(message, LinkMessage):
                self._exact_from = max(self._exact_from, min(message.exact_from, k + settle))

    def _test(
        self, k: int, rows: list[np.ndarray], ys: list[float], off_design: bool, received: dict[int, Inbound]
    ) -> None:
        """Test step ``k``'s in-neighbours' messages, and publish the alarms (every vehicle weighs them).

        Only on the nominal network and on steps as designed: a step with a neighbour missing, a
        guess in the estimate or a switch starts the design's transient again, in which no test runs.
        Of the senders ``received`` says are exactly on the design, the exact agreement is tested too.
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
        alarms = self.monitor.test(
            k,
            predicted[senders],
            np.array(ys)[senders],
            stacked[senders],
            self.xhat,
            self._exact_senders(k, received),
        )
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
            "vehicle %d joined at step %s from %d neighbours' estimates",
            self.vehicle,
            self.clock.k,
            len(theirs),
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
        gone_past = self.clock.gone_past(k) - received.keys()  # the later steps are still buffered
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
