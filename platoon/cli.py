"""The ``platoon`` command line: design gains, simulate, run the platoon.

Every user mistake (bad config, missing gain book, unknown scenario) ends with
one ``platoon: error: ...`` line and exit status 2; a design that finds no gain
exits with 1. Nothing a user can get wrong prints a traceback.

The commands that design, simulate, plot or show a run import what does it
(cvxpy, scipy, matplotlib, rerun: 3 s of a start) where they need it, so the
others start in a fraction of a second: ``platoon fault`` is timed against a
running platoon, by an operator or a test.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import textwrap
import time
import tomllib
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from dataclasses import replace
from pathlib import Path

from platoon import versions
from platoon.core.config import (
    CONSENSUS,
    SECURITY_MODES,
    Config,
    ConfigError,
    HostSettings,
    dump_toml,
    load_config,
    parse_config,
)
from platoon.core.errors import DesignError, PlatoonError
from platoon.core.gainfile import (
    DESIGN_FILE,
    GAINS_FORMAT,
    GainBookError,
    design_rhos,
    designed_for,
    is_current,
    load_vehicle_gains,
    read_design,
    scenario_network,
)
from platoon.deploy.compose import render_compose
from platoon.deploy.launcher import (
    RunPlan,
    free_loopback_port,
    process_commands,
    run_processes,
    with_free_port,
)
from platoon.deploy.layout import HostPlan, host_plans, mesh_protocol
from platoon.deploy.netns import (
    EmulatedHosts,
    can_emulate_hosts,
    enter_private_network,
    in_private_network,
    run_ip,
)
from platoon.deploy.process_args import (
    LOG_LEVELS,
    PACES,
    exit_before_open,
    int_at_least,
    parse_loss,
    run_name_argument,
)
from platoon.deploy.run_files import RECORDING, TRAFFIC_LOG, segments
from platoon.deploy.scenario import HOST_ACTIONS, load_scenario
from platoon.deploy.security import client_roles, credentials_path, read_manifest, write_secrets
from platoon.deploy.transport import (
    LivelinessWatch,
    SessionFiles,
    StoppedBeforeOpen,
    TransportError,
    check_endpoints,
    open_session,
    zenoh_config,
)
from platoon.deploy.wire import FAULT_ACTIONS, MAX_DELAY_MS, ROAD_ACTIONS, Fault, Keys, encode
from platoon_logger.foxglove import export_foxglove
from platoon_logger.mcap_log import GAP_CAUSES, RunLog
from platoon_logger.replay import RecordedRun, open_recorded_run, republish
from platoon_logger.traffic import RunTraffic

__all__ = ["main"]

#: Scenarios ``platoon simulate --scenario all`` runs: the paper's three experiments.
PAPER_SCENARIOS = ("nominal", "link-1-3", "node-3")
#: ``--rerun`` given without a URL: spawn a viewer.
SPAWN = "spawn"


def _say(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _say_if_recovered(mcap: Path, log: RunLog) -> None:
    """Tell the user a log was read back from an unfinished file, and how many messages it held.

    The count is every recorded message, the logger's own marks too, once ``log`` has been read.
    """
    if log.recovered:
        _say(f"{mcap} was not finished (logger killed?): recovered {len(log)} messages")


def default_gains_dir(config: Config) -> Path:
    """Where a config's gain book lives unless ``--gains`` says otherwise (one per design method)."""
    design = config.design
    suffix = "" if design.method == "ccl" else f"-{design.method}"
    suffix += f"-{design.consensus}" if design.consensus != design.default_consensus(design.method) else ""
    suffix += f"-rho{design.max_rho:g}" if design.method == "h2" and design.max_rho else ""
    return Path("build") / config.name / f"gains{suffix}"


def _load_with_design(args: argparse.Namespace) -> Config:
    """The config of ``args.config`` with ``--method``, ``--max-rho`` and ``--consensus`` applied.

    ``--max-rho`` and ``--consensus`` imply ``h2``; a new method brings its own
    default consensus unless ``--consensus`` names one.
    """
    config = load_config(args.config)
    overrides = {}
    if args.method is not None:
        overrides["method"] = args.method
    if args.max_rho is not None:
        if not 0 <= args.max_rho < 1:
            raise ConfigError(f"--max-rho must be in [0, 1), got {args.max_rho}")
        overrides["method"], overrides["max_rho"] = overrides.get("method", "h2"), args.max_rho
    if args.consensus is not None:
        overrides["method"], overrides["consensus"] = overrides.get("method", "h2"), args.consensus
    if not overrides:
        return config
    method = overrides.get("method", config.design.method)
    if "consensus" not in overrides and method != config.design.method:
        overrides["consensus"] = config.design.default_consensus(method)
    if method == "ccl" and overrides.get("consensus", config.design.consensus) != "average":
        raise ConfigError("--consensus other than 'average' needs --method h2")
    return replace(config, design=replace(config.design, **overrides))


def ensure_gain_book(
    config: Config, chosen: Path | None, workers: int, progress: Callable[..., None] | None
) -> Path:
    """The gain book to use: ``chosen`` as it is (``--gains``), else the default one, kept current.

    A design is told to ``progress`` (see :func:`_progress`).

    A book the user names is never overwritten, even if it was designed for other
    settings (another method, say): that is how one runs a config with ``h2`` gains.
    """
    if chosen is not None and (chosen / DESIGN_FILE).is_file():
        design = read_design(chosen)
        written = design.get("gains_format", "platoon-gains/2")  # format 2 did not say
        if written != GAINS_FORMAT:
            raise GainBookError(
                f"{chosen}: its gain files are {written}, this version reads {GAINS_FORMAT}:"
                f" design it again (platoon design CONFIG --out {chosen})"
            )
        if not designed_for(config, chosen, design):
            _say(f"note: {chosen} was designed for other settings than {config.name}'s; using it as it is")
        return chosen
    directory = chosen or default_gains_dir(config)
    if not is_current(config, directory):
        from platoon.core.gainbook import write_gain_book

        _say(f"designing gains for every failure scenario into {directory} ...")
        write_gain_book(config, directory, progress=progress, workers=workers)
    return directory


def _cmd_design(args: argparse.Namespace) -> int:
    from platoon.core.gainbook import write_gain_book

    config = _load_with_design(args)
    out = args.out or default_gains_dir(config)
    designed = write_gain_book(
        config, out, progress=_progress("designing", args, "scenario"), workers=args.workers
    )
    print(
        f"{'scenario':<12} {'vehicles':<10} {'rho':>7} {'MSE p/KF':>9} {'v/KF':>6} {'iter':>5} {'seconds':>8}"
        "  connectivity"
    )
    for done in designed:
        r = done.record
        vehicles = ",".join(str(v) for v in r["vehicles"])
        ratio = r["mse_ratio"]
        print(
            f"{r['id']:<12} {vehicles:<10} {r['rho']:7.4f} {ratio['p']:9.2f} {ratio['v']:6.2f} "
            f"{r['iterations']:5d} {r['seconds']:8.1f}  "
            f"node {r['node_connectivity']}, link {r['link_connectivity']}"
            + (f"; {r['renamed_from']}'s, renamed" if "renamed_from" in r else "")
        )
    print(f"gain book written to {out}")
    return 0


def _scenario_summary(
    config: Config, gains: Path, scenario_id: str, steps: int, seed: int, runs: int, progress=None
):
    from platoon.core.estimation import information_limit_mse, per_vehicle_filter
    from platoon.core.simulation import predicted_mse, simulate, simulate_rounds, summarize

    records = {record["id"]: record for record in read_design(gains)["scenarios"]}
    if scenario_id not in records:
        raise GainBookError(f"scenario {scenario_id!r} is not in the gain book; it has {', '.join(records)}")
    record = records[scenario_id]
    network = scenario_network(record)
    steady_from = min(config.simulation.steady_from, steps // 2)
    if config.exchanges > 1:  # relayed news: every vehicle's filter of every vehicle, no gains
        q, r = config.inputs.variance, config.noise_variance
        result = simulate_rounds(config, network, steps, seed, config.exchanges, runs, progress)
        predicted = information_limit_mse(config.model, network, q, r, config.exchanges)
        rho = per_vehicle_filter(config.model, q, r).rho
        return result, summarize(result, scenario_id, rho, steady_from, predicted)
    observers = {v: load_vehicle_gains(gains, v, config.model)[scenario_id] for v in network.vehicles}
    result = simulate(config, observers, steps, seed, runs, progress)
    predicted = predicted_mse(config, observers)
    return result, summarize(result, scenario_id, record["rho"], steady_from, predicted)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from platoon.core.plots import MsePanel, plot_mse
    from platoon.core.simulation import PAPER_RHO

    config = _load_with_design(args)
    if config.plant.leave:  # (and so enter, which comes after a leave)
        raise ConfigError(
            f"{args.config}: [plant] leave is played over processes (platoon up), where the others "
            "switch when the vehicle falls silent; platoon simulate tracks a fixed platoon "
            "(--scenario node-N: without vehicle N from the start)"
        )
    gains = ensure_gain_book(config, args.gains, args.workers, _progress("designing", args, "scenario"))
    steps = args.steps or config.simulation.steps
    seed = config.seed if args.seed is None else args.seed
    scenario_ids = PAPER_SCENARIOS if args.scenario == "all" else (args.scenario,)
    out = Path(args.out or Path("runs") / config.name / "simulate")
    entries, panels = [], []
    for scenario_id in scenario_ids:
        progress = _progress(f"simulating {scenario_id}", args, "run") if args.runs > 1 else None
        result, entry = _scenario_summary(config, gains, scenario_id, steps, seed, args.runs, progress)
        entries.append(entry)
        panels.append(
            MsePanel(
                f"{scenario_id}: rho = {entry['rho']:.3f}",
                config.platoon.T,
                result.vehicles,
                result.mse(),
                result.kalman_mse(),
            )
        )
    out.mkdir(parents=True, exist_ok=True)
    summary = {
        "format": "platoon-summary/1",
        "config": config.name,
        "seed": seed,
        "scenarios": entries,
        "versions": versions(),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    plot_mse(panels, out / "mse.png")
    print(
        f"{'scenario':<12} {'rho':>7} {'paper':>7}   {'MSE p':>9} {'KF p':>9} {'ratio p':>8} {'ratio v':>8}"
    )
    for entry in entries:
        worst_p = max(entry["ratio"].values(), key=lambda r: r["p"])
        mean_p = sum(m["p"] for m in entry["mse"].values()) / len(entry["mse"])
        paper = PAPER_RHO.get(entry["scenario"])
        print(
            f"{entry['scenario']:<12} {entry['rho']:7.3f} {paper if paper else '-':>7}   {mean_p:9.4f} "
            f"{entry['kalman_mse']['p']:9.4f} {worst_p['p']:8.2f} {worst_p['v']:8.2f}"
        )
    print(f"wrote {out / 'summary.json'} and {out / 'mse.png'}")
    return 0


def _run_hosts(config: Config, why_not_emulated: str | None) -> tuple[tuple[HostPlan, ...], bool]:
    """The run's hosts, their routers' endpoints, and whether they are emulated (network namespaces).

    Without ``[hosts]`` one router on the config's endpoint (port 0: a free
    one); with them, each host's router on its address, or, when the hosts
    cannot be emulated, on a free loopback port each.
    """
    protocol = "tls" if config.security.mode == "tls" else "tcp"
    endpoint = config.zenoh.router
    if protocol == "tls" and endpoint.startswith("tcp/"):
        endpoint = "tls/" + endpoint.removeprefix("tcp/")  # the same address, over TLS
    endpoint = with_free_port(endpoint)
    emulated = bool(config.hosts) and why_not_emulated is None
    mesh = mesh_protocol(config)

    def endpoints(host: HostSettings) -> tuple[tuple[str, ...], str, str]:
        if emulated:
            local, public = (
                f"{protocol}/{host.address}:{host.port}",
                f"{mesh}/{host.address}:{host.mesh_port}",
            )
        else:
            local, public = (f"{p}/127.0.0.1:{free_loopback_port()}" for p in (protocol, mesh))
        return (local, public), local, public

    hosts = host_plans(config, endpoints, (endpoint, endpoint), config.zenoh.router_peers)
    return hosts, emulated


def _cmd_up(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    if args.security is not None:
        config = parse_config({**config.to_dict(), "security": {"mode": args.security}}, str(args.config))
    why_not_emulated = can_emulate_hosts() if config.hosts else None
    if config.hosts and args.loopback:
        why_not_emulated = "--loopback"
    if config.hosts and why_not_emulated is None and not in_private_network():
        enter_private_network(args.argv)  # from here on nothing of the run can reach another machine
    check_endpoints(config)
    if config.plant.source == "sumo":
        from platoon.core.sumo_plant import require_sumo

        require_sumo()  # here, before a process is started: the plant's would be its last words
    gains = ensure_gain_book(config, args.gains, args.workers, _progress("designing", args, "scenario"))
    out = Path(args.out or Path("runs") / config.name / "up")
    out.mkdir(parents=True, exist_ok=True)
    # The processes read the config as run, --security included; the file also documents the run.
    config_path = out / "config.toml"
    config_path.write_text(dump_toml(config.to_dict()))
    run = args.run or config.name
    mode = config.security.mode
    secrets = None
    if mode != "open":
        secrets = args.secrets or out / "secrets"
        if args.secrets is not None:
            read_manifest(args.secrets, config, run, mode)
        else:
            write_secrets(secrets, config, run, tls=mode == "tls")
    hosts, emulated = _run_hosts(config, why_not_emulated)
    seed = config.seed if args.seed is None else args.seed
    plan = RunPlan(
        config_path=str(config_path),
        run=run,
        vehicles=config.network.vehicles,
        hosts=hosts,
        pace=args.pace,
        steps=args.steps or config.simulation.steps,
        seed=seed,
        gains=str(gains),
        out=str(out),
        lease_ms=config.zenoh.lease_ms,
        losses=tuple(f"{loss.src}:{loss.dst}:{loss.p}:{loss.p_bad}" for loss in args.loss),
        scenario=str(args.scenario) if args.scenario else None,
        log_level=args.log_level,
        secrets=None if secrets is None else str(secrets),
    )
    events = load_scenario(args.scenario, config) if args.scenario else []
    for loss in args.loss:
        if (loss.src, loss.dst) not in config.links:
            raise ConfigError(f"--loss {loss.src}:{loss.dst}: there is no link {loss.src} -> {loss.dst}")
    security = "open to anyone who reaches it" if secrets is None else f"{mode}, secrets in {secrets}"
    routers = ", ".join(f"{host.router} on {host.local}" for host in hosts)
    _say(
        f"starting {len(process_commands(plan))} processes ({routers}; {security}), "
        f"run {plan.run!r}, pace {plan.pace}"
    )
    if config.hosts and not emulated:
        _say(f"not emulating the {len(hosts)} hosts ({why_not_emulated}): each host's router on loopback")
    if emulated:
        _say(f"emulating {len(hosts)} hosts, each its own network namespace (private to pid {os.getpid()})")
    mcap = out / TRAFFIC_LOG
    for old in segments(mcap):  # a logger writes the first segment not yet written: none of them
        old.unlink()
    (out / RECORDING).unlink(missing_ok=True)  # an earlier run's, which a failed end would leave
    with EmulatedHosts(config.hosts) if emulated else nullcontext() as emulation:
        outcomes = run_processes(
            plan, out, say=_say, events=events, progress=_progress("running", args, "step"), hosts=emulation
        )
    if not mcap.is_file():
        _say(f"platoon: error: the logger wrote no {mcap}; see {out / 'logs' / 'logger.log'}")
        return 1
    log = RunLog(mcap)
    traffic = RunTraffic.from_log(Keys(plan.run), config.network.vehicles, log)
    recovered = log.recovered
    _say_if_recovered(mcap, log)
    for gap in traffic.logger_gaps:
        why = GAP_CAUSES[gap["cause"]]
        _say(
            f"the log has a gap of {gap['seconds']:.2f} s ({why}) between steps "
            f"{gap['last_step_before']} and {gap['first_step_after']}"
        )
    if 0 not in traffic.truth:
        _say(f"platoon: error: {mcap} holds no step of the run; see the logs in {out / 'logs'}")
        return 1
    shutil.copyfile(gains / DESIGN_FILE, out / DESIGN_FILE)  # the run's rho per topology
    rhos = design_rhos(out)
    processes = {o.role: {"pid": o.pid, "returncode": o.returncode} for o in outcomes}
    # Imported once the run is over: its matplotlib and Rerun are 2 s of CPU before the first step.
    from platoon_logger.report import write_run_outputs

    summary, _ = write_run_outputs(
        out,
        Keys(plan.run),
        config,
        traffic,
        rhos,
        plan.pace,
        recovered,
        processes,
        seed,
        recording=True,
    )
    entry = summary["scenarios"][0]
    for phase in entry["phases"]:
        _say(f"{phase['scenario']}, steps {phase['first_step']}-{phase['last_step']}:")
        for vehicle, ratio in phase["ratio"].items():
            _say(
                f"  vehicle {vehicle}: position MSE {phase['mse'][vehicle]['p']:.4f} "
                f"= {ratio['p']:.2f} x centralized"
            )
    if entry["deployment"]["counters_missing"]:
        killed = {o.role for o in outcomes if o.returncode is not None and o.returncode < 0}
        missing = [
            role + (" (killed)" if role in killed else "") for role in entry["deployment"]["counters_missing"]
        ]
        _say(f"the log lacks the counters of {', '.join(missing)}; see {out / 'logs'}")
    crashed = [o for o in outcomes if o.crashed]
    for outcome in outcomes:
        if outcome.returncode not in (0, None):
            _say(f"{outcome.role} (pid {outcome.pid}) exited with {outcome.returncode}; see {out / 'logs'}")
    print(f"wrote {out}/summary.json, {TRAFFIC_LOG}, {RECORDING}, mse.png")
    return 1 if crashed else 0


def _cmd_secrets(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    mode = args.mode or ("auth" if config.security.mode == "open" else config.security.mode)
    run = args.run or config.name
    write_secrets(args.out, config, run, tls=mode == "tls")
    roles = len(client_roles(config)) + 1  # and the router's
    print(f"wrote {mode} secrets of run {run!r} for {roles} roles into {args.out}")
    return 0


def _cmd_fault(args: argparse.Namespace) -> int:
    if args.run_dir is not None:
        try:
            run = json.loads((args.run_dir / "run.json").read_text())
        except (OSError, json.JSONDecodeError):
            raise ConfigError(f"{args.run_dir}: no run.json of a running platoon here") from None
        run_name, endpoint = run["run"], run["endpoint"]
        if args.action in HOST_ACTIONS:
            return _host_fault(args, run)
        if args.credentials is None and "secrets" in run:
            args.credentials = credentials_path(run["secrets"], "operator")
        namespace = run.get("network_namespace")
        if namespace is not None and _launcher_network(namespace) != os.readlink("/proc/self/ns/net"):
            # The run's routers are in the launcher's private network namespace.
            command = [sys.executable, "-m", "platoon.cli", *args.argv]
            os.execvp("nsenter", ["nsenter", f"--net=/proc/{namespace}/ns/net", "--", *command])
    elif args.action in HOST_ACTIONS:
        raise ConfigError(f"{args.action} needs the run's directory: --run-dir DIR")
    elif args.run and args.connect:
        run_name, endpoint = args.run, args.connect
    else:
        raise ConfigError("say which run: --run-dir DIR, or --run NAME --connect ENDPOINT")
    fault, needed = _fault_of(args)
    if not (0 <= args.p <= 1 and 0 <= args.p_bad <= 1):
        raise ConfigError("--p and --p-bad must lie in [0, 1]")
    if not (0 <= args.ms <= MAX_DELAY_MS and 0 <= args.jitter_ms <= MAX_DELAY_MS):
        raise ConfigError(f"--ms and --jitter-ms must lie in [0, {MAX_DELAY_MS:.0f}]")
    if not args.timeout > 0:
        raise ConfigError("--timeout must be positive")
    keys = Keys(run_name)
    files = SessionFiles(credentials=args.credentials)
    config = zenoh_config("client", 500, connect=[endpoint], connect_timeout_ms=3000, files=files)
    with open_session(config, [endpoint]) as session:
        # Nobody keeps a fault for later: put before its receiver has subscribed (a run that has
        # just started, a vehicle restarting) it reaches nobody. A role's token follows its
        # subscriptions, so the fault waits for its receiver's, and for the logger's to record it.
        watch = LivelinessWatch(session, keys)
        running = watch.wait_for(needed, args.timeout)
        missing = sorted(needed - watch.roles())
        watch.undeclare()
        if not running:
            raise TransportError(
                f"{' and '.join(missing)} of run {run_name!r} not running after {args.timeout:g} s:"
                " the fault was not sent"
            )
        publisher = session.declare_publisher(keys.fault)
        publisher.put(encode(fault))
        publisher.undeclare()
    what = {"sensor": f"vehicle {fault.src}'s sensor: {fault.kind}", "clear": f"vehicle {fault.src}"}
    print(f"{args.action} {what.get(args.action, f'{fault.src} -> {fault.dst}')} sent to run {run_name!r}")
    return 0


def _fault_of(args: argparse.Namespace) -> tuple[Fault, set[str]]:
    """The fault ``platoon fault`` is told to send, and the roles that must run to hear it."""
    from platoon.core.misbehaviour import MisbehaviourError, SensorFault

    ids = [int(part) for part in args.target if part.isdigit() and int(part) > 0]
    if args.action == "clear":
        if len(args.target) != 1 or len(ids) != 1:
            raise ConfigError("clear takes a vehicle: ID")
        return Fault("clear", ids[0], ids[0]), {"logger"}
    if args.action == "sensor":
        if len(args.target) != 2 or len(ids) != 1 or not args.target[0].isdigit():
            raise ConfigError("sensor takes a vehicle and a kind of fault: ID bias|drift|stuck|spikes|noise")
        try:  # checked as a config's [faults] sensor entry is
            sensor = SensorFault(ids[0], args.target[1], 1, args.size, args.steps, args.p)
        except MisbehaviourError as error:
            raise ConfigError(str(error)) from None
        fault = Fault("sensor", ids[0], ids[0], p=sensor.probability, kind=sensor.kind, size=sensor.size)
        return replace(fault, steps=sensor.steps), {"plant", "logger"}
    if len(args.target) != 2 or len(ids) != 2:
        raise ConfigError(f"{args.action} takes a link: SRC DST, two vehicle ids")
    src, dst = ids
    fault = Fault(args.action, src, dst, args.p, args.p_bad, ms=args.ms, jitter_ms=args.jitter_ms)
    return fault, {f"vehicle-{src}", "logger"}


def _launcher_network(pid: int) -> str:
    """The network namespace of the run's launcher, process ``pid``, as ``/proc`` names it."""
    try:
        return os.readlink(f"/proc/{pid}/ns/net")
    except OSError:
        raise ConfigError(f"the run's launcher (pid {pid}) is gone") from None


def _host_fault(args: argparse.Namespace, run: dict) -> int:
    """``host-down NAME`` / ``host-up NAME``: set the emulated host's network device down or up.

    The device is in the launcher's private network namespace: ``ip`` runs there.
    """
    if len(args.target) != 1:
        raise ConfigError(f"{args.action} takes one host's name")
    host = args.target[0]
    if "network_namespace" not in run:
        raise ConfigError(
            "this run does not emulate its hosts (`platoon up` of a [hosts] layout as root does): to take"
            " a host down, kill its processes (their pids are in processes.json)"
        )
    if host not in run["hosts"]:
        raise ConfigError(f"no host {host!r} in the run; its hosts are {', '.join(run['hosts'])}")
    launcher = run["network_namespace"]
    _launcher_network(launcher)  # or say that it is gone
    state = "down" if args.action == "host-down" else "up"
    run_ip("link", "set", EmulatedHosts.device(host), state, namespace_of=launcher)
    print(f"{args.action} {host}: done in run {run['run']!r}")
    return 0


def _progress(label: str, args: argparse.Namespace, unit: str = "it") -> Callable[..., None] | None:
    """Progress with an ETA on stderr, as ``update(done, total, line=None)``; None with ``-q``.

    On a terminal a tqdm bar, with each ``line`` printed above it; elsewhere (a
    log file) each ``line`` and, at every quarter, tqdm's one-line summary.
    """
    from tqdm import tqdm

    bar: list[tqdm] = []
    began, quarter = time.monotonic(), [-1]

    def on_terminal(done: int, total: int, line: str | None = None) -> None:
        if not bar:
            bar.append(tqdm(total=total, desc=label, unit=unit, file=sys.stderr))
        if line is not None:
            bar[0].write(line, file=sys.stderr)
        bar[0].update(done - bar[0].n)
        if done >= total:
            bar[0].close()

    def in_a_log(done: int, total: int, line: str | None = None) -> None:
        if line is not None:
            print(f"{label} [{done}/{total}] {line}", file=sys.stderr, flush=True)
        elif 4 * done // max(total, 1) != quarter[0]:
            quarter[0] = 4 * done // max(total, 1)
            meter = tqdm.format_meter(done, total, time.monotonic() - began, prefix=label, unit=unit)
            print(meter, file=sys.stderr, flush=True)

    if args.quiet:
        return None  # and with no one to tell, nothing follows the work for it (platoon up's steps)
    return on_terminal if sys.stderr.isatty() else in_a_log


def _cmd_replay(args: argparse.Namespace) -> int:
    from platoon_logger.viewer import require_display, require_viewer_at

    if args.screenshot is not None and args.rerun != SPAWN:
        raise ConfigError("--screenshot goes with --rerun and no URL: the viewer it spawns takes the picture")
    # Checked before the log is decoded, which takes a while for a long run.
    if args.rerun == SPAWN:
        if args.screenshot is None:
            require_display()
    elif args.rerun is not None:
        require_viewer_at(args.rerun)
    recorded = open_recorded_run(args.mcap, args.config)
    _say_if_recovered(args.mcap, recorded.log)
    if args.zenoh:
        return _replay_onto_zenoh(args, recorded)
    return _replay_into_rerun(args, recorded)


def _replay_onto_zenoh(args: argparse.Namespace, recorded: RecordedRun) -> int:
    if not args.connect:
        raise ConfigError("--zenoh needs --connect ENDPOINT (the router of the live platoon or logger)")
    target = Keys(args.run or recorded.run)
    files = SessionFiles(credentials=args.credentials)
    config = zenoh_config("client", 500, connect=[args.connect], connect_timeout_ms=5000, files=files)
    with open_session(config, [args.connect]) as session:
        if args.wait_for:
            watch = LivelinessWatch(session, target)
            if not watch.wait_for({args.wait_for}, timeout=30):
                _say(f"no {args.wait_for} in run {target.run!r} after 30 s: replaying anyway")
            watch.undeclare()
        count = republish(
            session,
            recorded.log,
            Keys(recorded.run),
            target,
            args.speed,
            _progress("replay", args, "msg"),
        )
    print(f"replayed {count} messages of run {recorded.run!r} as run {target.run!r}")
    return 0


def _replay_into_rerun(args: argparse.Namespace, recorded: RecordedRun) -> int:
    from platoon_logger.rerun_view import stream_recording, write_recording
    from platoon_logger.viewer import spawn_viewer

    traffic = RunTraffic.from_log(
        Keys(recorded.run), recorded.config.network.vehicles, recorded.log, _progress("decoding", args, "msg")
    )
    if args.save:
        write_recording(args.save, recorded.run, recorded.config, traffic)
        print(f"wrote {args.save}")
        return 0
    if args.rerun != SPAWN:
        stream_recording(args.rerun, recorded.run, recorded.config, traffic)
        print(f"sent run {recorded.run!r} to the Rerun viewer at {args.rerun}")
        return 0
    headless = args.screenshot is not None
    with spawn_viewer(headless, args.window_size if headless else None) as viewer:
        _say(f"Rerun viewer: pid {viewer.process.pid}, {viewer.url}")
        last_step = viewer.stream(recorded.run, recorded.config, traffic)
        if headless:
            viewer.wait_until_showing(last_step)
            taken = viewer.save_screenshot(args.screenshot)
            print(f"wrote {args.screenshot}: steps 0-{last_step} of run {recorded.run!r}")
            _say(f"the viewer's picture settled after {taken} screenshots")
        else:
            print(f"showing run {recorded.run!r} in the Rerun viewer")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    recorded = open_recorded_run(args.mcap, args.config)
    written, skipped = export_foxglove(recorded.log, Keys(recorded.run), args.foxglove)
    note = f" ({skipped} that do not decode left out)" if skipped else ""
    print(f"wrote {args.foxglove}: {written} messages as JSON{note}")
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from platoon_logger.report import write_report

    mcap = args.run / TRAFFIC_LOG if args.run.is_dir() else args.run
    recorded = open_recorded_run(mcap, args.config)
    _say_if_recovered(mcap, recorded.log)
    rhos = design_rhos(mcap.parent) if (mcap.parent / DESIGN_FILE).is_file() else {}
    pace = recorded.log.metadata.get("config", {}).get("pace", "unknown")
    out = args.out or mcap.parent / "report"
    path = write_report(
        out,
        Keys(recorded.run),
        recorded.config,
        recorded.log,
        rhos,
        pace,
        progress=_progress("decoding", args, "msg"),
    )
    print(f"wrote {path} (with summary.json, mse.png, estimates.png, topology.png)")
    return 0


def _cmd_tune(args: argparse.Namespace) -> int:
    import numpy as np

    from platoon.core.tuning import fit_variances
    from platoon_logger.traffic import RunTraffic

    mcap = args.run / TRAFFIC_LOG if args.run.is_dir() else args.run
    recorded = open_recorded_run(mcap, args.config)
    _say_if_recovered(mcap, recorded.log)
    config = recorded.config
    vehicles = config.network.vehicles
    traffic = RunTraffic.from_log(Keys(recorded.run), vehicles, recorded.log)
    steps = range(1, traffic.steps + 1)
    y = np.array([[traffic.measurements[v].get(k, np.nan) for v in vehicles] for k in steps])
    truth = None
    if not args.without_truth and all(k in traffic.truth for k in steps):
        truth = np.array([traffic.truth[k][0::3] for k in steps])
    if len(y) < 100:
        raise ConfigError(f"{mcap}: {len(y)} steps recorded, too few to fit a model to (100 at least)")
    fit = fit_variances(config.model, y, truth)
    print(f"fitted to {fit.samples} measurements of {len(y)} steps ({mcap})")
    print(
        f"input variance q = {fit.input_variance:.4g} (95%: {fit.input_interval[0]:.4g} .. "
        f"{fit.input_interval[1]:.4g}); the config says {config.inputs.variance:g}"
    )
    how = "from the recorded truth" if fit.noise_from_truth else "from the measurements alone"
    print(
        f"noise variance r = {fit.noise_variance:.4g} (95%: {fit.noise_interval[0]:.4g} .. "
        f"{fit.noise_interval[1]:.4g}, {how}); the config says {config.noise_variance:g}"
    )
    data = config.to_dict()
    data["name"] = f"{config.name}-tuned"
    data["inputs"]["variance"] = fit.input_variance
    data["sensing"]["noise_variance"] = fit.noise_variance
    if args.monitor:
        data["monitor"]["enabled"] = True
    out = args.out or mcap.parent / "tuned.toml"
    header = f"# {config.name}'s config with the variances `platoon tune` fitted to {mcap}.\n"
    parse_config(tomllib.loads(header + dump_toml(data)), str(out))  # what we write must load
    out.write_text(header + dump_toml(data))
    print(f"wrote {out}: design with it (platoon design {out}) to use the fit")
    return 0


def _cmd_compose(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    if config.plant.source == "sumo":
        raise ConfigError(
            f"{args.config}: [plant] source 'sumo' runs natively only (platoon up): "
            "the image holds the project's dependencies, not the sumo extra"
        )
    steps = args.steps or config.simulation.steps
    text = render_compose(config, str(args.config), steps, args.pace, args.host)
    if args.out is None:
        sys.stdout.write(text)
    else:
        Path(args.out).write_text(text)
        print(f"wrote {args.out}")
    return 0


def _cmd_network_check(args: argparse.Namespace) -> int:
    from platoon.core.netdesign import information_limits, ring
    from platoon.core.survivable import check_network

    config = load_config(args.config)
    network = config.network
    report = check_network(network, config.model)
    noise = (config.model, config.inputs.variance, config.noise_variance)
    limits = information_limits(network, *noise)
    ring_limit = float(information_limits(ring(network.n), *noise).max())
    diameter = network.diameter()
    rounds = [r for r in (2, 3) if r < diameter] + [diameter]
    by_rounds = {r: float(information_limits(network, *noise, rounds=r).max()) for r in rounds}
    if args.json:
        limit = {"information_limit": limits.tolist(), "by_rounds": by_rounds, "ring": ring_limit}
        print(json.dumps({**report.to_dict(), **limit}, indent=2))
        return 0

    def names(failures) -> str:
        return "; ".join(", ".join(map(str, f)) for f in failures) or "none"

    worst = int(limits.argmax())
    print(f"vehicles {network.n}, links {len(config.links)}, diameter {diameter}")
    print(f"node connectivity {report.node_connectivity}, link connectivity {report.link_connectivity}")
    print(f"link failures (1 or 2) that break strong connectivity: {names(report.breaking_links)}")
    print(f"vehicle failures (1 or 2) that break strong connectivity: {names(report.breaking_vehicles)}")
    print(f"scenarios with fixed modes: {', '.join(report.fixed_mode_failures) or 'none'}")
    print(
        f"information limit (position MSE over the centralized filter's, one exchange a sample): "
        f"worst {limits[worst]:.3f} (vehicle {network.vehicles[worst]}), mean {limits.mean():.3f}; "
        f"the ring of {network.n}: {ring_limit:.3f}"
    )
    every = ", ".join(f"{by_rounds[r]:.3f} (rounds = {r}{', all' if r == diameter else ''})" for r in rounds)
    print(f"with rounds within the sample, worst: {every}")
    return 0


def _cmd_network_design(args: argparse.Namespace) -> int:
    from platoon.core.netdesign import design_network, information_limits, ring

    base = load_config(args.base)
    noise = (base.model, base.inputs.variance, base.noise_variance)
    started = time.perf_counter()
    designed = design_network(args.vehicles, args.kappa, args.in_degree, args.reach, *noise, seed=args.seed)
    seconds = time.perf_counter() - started
    network = designed.network
    ring_limit = float(information_limits(ring(args.vehicles), *noise).max())
    data = base.to_dict()
    data["name"] = args.out.stem
    data["platoon"]["vehicles"] = args.vehicles
    data["network"]["links"] = [list(link) for link in network.links]
    # The design that reaches the limit the network was chosen for (CCL's stability alone does not).
    data["design"].update(method="h2", consensus="per-target")
    constraints = f"{len(network.links) // args.vehicles} in-links a vehicle" + (
        "" if args.reach is None else f", links spanning at most {args.reach} places"
    )
    header = (
        f"{args.kappa}-node and {args.kappa}-link connected network for {args.vehicles} vehicles "
        f"({constraints}) from `platoon network design`, chosen for the least worst information limit: "
        f"{designed.worst:.3f}x the centralized filter's position MSE (the ring of {args.vehicles}: "
        f"{ring_limit:.3f}x). Design h2 with per-target weights; other settings from {args.base}."
    )
    text = textwrap.fill(header, 100, initial_indent="# ", subsequent_indent="# ") + "\n" + dump_toml(data)
    written = parse_config(tomllib.loads(text), str(args.out))  # what we write must load
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(
        f"wrote {args.out}: {len(network.links)} links ({constraints}), node connectivity "
        f"{written.network.node_connectivity()}, link connectivity {written.network.link_connectivity()}"
    )
    print(
        f"information limit (position MSE over the centralized filter's, worst vehicle): "
        f"{designed.worst:.3f}, the ring of {args.vehicles}: {ring_limit:.3f} "
        f"(searched with symmetry {designed.symmetry}, {designed.evaluations} networks in {seconds:.1f} s)"
    )
    return 0


def _window_size(text: str) -> str:
    width, _, height = text.partition("x")
    if not (width.isdigit() and height.isdigit() and int(width) >= 100 and int(height) >= 100):
        raise argparse.ArgumentTypeError(f"must be WIDTHxHEIGHT in pixels, at least 100x100, got {text!r}")
    return text


_positive_int = int_at_least(1)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="platoon", description="Distributed observer for a platoon of connected vehicles."
    )
    parser.add_argument(
        "--version",
        action="version",
        version="%(prog)s " + ", ".join(f"{name} {number}" for name, number in versions().items()),
    )
    parser.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=0,
        help="the platoon's processes log more (-v: debug lines)",
    )
    parser.add_argument(
        "-q",
        "--quiet",
        action="count",
        default=0,
        help="less: no progress bars, the processes log warnings (-qq: errors) only",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    workers = {
        "type": _positive_int,
        "default": min(2, os.cpu_count() or 1),
        "help": "design processes (default: %(default)s)",
    }

    design = sub.add_parser("design", help="design the gain book for every failure scenario")
    design.add_argument("config", help="TOML config file")
    design.add_argument("--out", type=Path, help="gain book directory (default: build/<name>/gains[-h2...])")
    design.add_argument("--workers", **workers)
    design.set_defaults(run_command=_cmd_design)
    method = {"choices": ("ccl", "h2"), "help": "design method (default: the config's)"}
    max_rho = {"type": float, "help": "h2 with rho(Ahat) <= this bound"}
    consensus = {"choices": CONSENSUS, "help": "h2 consensus weights (default per-target)"}
    design.add_argument("--method", **method)
    design.add_argument("--max-rho", **max_rho)
    design.add_argument("--consensus", **consensus)

    sim = sub.add_parser("simulate", help="in-process simulation of one scenario or the paper's three")
    sim.add_argument("config", help="TOML config file")
    sim.add_argument("--scenario", default="nominal", help="scenario id, or 'all' for the paper's three")
    sim.add_argument("--steps", type=_positive_int, help="samples to simulate (default: from the config)")
    sim.add_argument("--seed", type=int, help="plant seed (default: from the config)")
    sim.add_argument("--runs", type=_positive_int, default=1, help="seeded runs to average the MSE over")
    sim.add_argument("--gains", type=Path, help="gain book directory (designed if absent or stale)")
    sim.add_argument("--out", type=Path, help="output directory (default: runs/<name>/simulate)")
    sim.add_argument("--workers", **workers)
    sim.add_argument("--method", **method)
    sim.add_argument("--max-rho", **max_rho)
    sim.add_argument("--consensus", **consensus)
    sim.set_defaults(run_command=_cmd_simulate)

    up = sub.add_parser(
        "up", help="run the platoon as separate processes over Zenoh (router, logger, plant, vehicles)"
    )
    up.add_argument("config", help="TOML config file")
    up.add_argument("--steps", type=_positive_int, help="samples to run (default: from the config)")
    up.add_argument(
        "--pace", choices=PACES, default="lockstep", help="lockstep (as fast as possible) or realtime"
    )
    up.add_argument("--seed", type=int, help="plant seed (default: from the config)")
    up.add_argument(
        "--run", type=run_name_argument, help="run name in every key (default: the config's name)"
    )
    up.add_argument("--gains", type=Path, help="gain book directory (designed if absent or stale)")
    up.add_argument("--out", type=Path, help="output directory (default: runs/<name>/up)")
    up.add_argument("--scenario", type=Path, help="timed failure events to play (configs/scenarios/*.toml)")
    up.add_argument(
        "--loss",
        type=parse_loss,
        action="append",
        default=[],
        metavar="SRC:DST:P[:P_BAD]",
        help="packet loss on a link: Bernoulli P, or Gilbert-Elliott with P_BAD (repeatable)",
    )
    up.add_argument(
        "--security",
        choices=SECURITY_MODES,
        help="override [security] mode (default auth: a password per role, access control per key)",
    )
    up.add_argument(
        "--loopback",
        action="store_true",
        help="run a [hosts] layout on loopback, a router per host, even as root (no emulated hosts)",
    )
    up.add_argument(
        "--secrets",
        type=Path,
        help="use these secrets (platoon secrets) instead of new ones in <out>/secrets",
    )
    up.add_argument("--workers", **workers)
    up.set_defaults(run_command=_cmd_up)

    secrets = sub.add_parser(
        "secrets", help="write a run's credentials: a password per role, access control, TLS certificates"
    )
    secrets.add_argument("config", help="TOML config file")
    secrets.add_argument("--out", type=Path, required=True, help="directory to write (replaced: rotation)")
    secrets.add_argument("--run", type=run_name_argument, help="run name (default: the config's name)")
    secrets.add_argument(
        "--mode",
        choices=SECURITY_MODES[1:],
        help="auth, or tls for certificates too (default: the config's [security] mode, auth if open)",
    )
    secrets.set_defaults(run_command=_cmd_secrets)

    fault = sub.add_parser(
        "fault",
        help="cut or restore a link of a running platoon, set its loss or delay, or cut a host off",
    )
    operators = tuple(action for action in FAULT_ACTIONS if action not in ROAD_ACTIONS)  # (the plant's)
    fault.add_argument("action", choices=operators + HOST_ACTIONS)
    fault.add_argument(
        "target",
        nargs="+",
        help="a link (SRC DST); a host's name (host-down, host-up); a vehicle and a kind of fault (sensor "
        "ID bias|drift|stuck|spikes|noise); a vehicle (clear ID, an isolated one back in)",
    )
    fault.add_argument(
        "--size", type=float, default=0.0, help="sensor: bias [m], drift [m/s], spikes [m], noise (a factor)"
    )
    fault.add_argument("--steps", type=int, default=0, help="sensor: how many steps (0: to the end)")
    fault.add_argument(
        "--p",
        type=float,
        default=0.0,
        help="loss: Bernoulli drop (or good -> bad); sensor: spikes' probability",
    )
    fault.add_argument(
        "--p-bad", type=float, default=0.0, help="loss: Gilbert-Elliott bad -> good probability"
    )
    fault.add_argument("--ms", type=float, default=0.0, help="delay: one-way delay [ms]")
    fault.add_argument("--jitter-ms", type=float, default=0.0, help="delay: jitter's standard deviation [ms]")
    fault.add_argument("--run-dir", type=Path, help="output directory of the run (reads its run.json)")
    fault.add_argument(
        "--run", type=run_name_argument, help="run name (with --connect, instead of --run-dir)"
    )
    fault.add_argument("--connect", help="router endpoint of the run")
    fault.add_argument(
        "--credentials", type=Path, help="the operator's file from platoon secrets (default: the run's)"
    )
    fault.add_argument(
        "--timeout",
        type=float,
        default=30.0,
        help="seconds to wait for the link's sender and the logger to be running (default: 30)",
    )
    fault.set_defaults(run_command=_cmd_fault)

    compose = sub.add_parser("compose", help="print or write the docker-compose.yml of a config")
    compose.add_argument("config", help="TOML config file")
    compose.add_argument(
        "--steps", type=_positive_int, help="samples the plant runs (default: from the config)"
    )
    compose.add_argument("--out", type=Path, help="file to write (default: standard output)")
    compose.add_argument(
        "--pace", choices=PACES, default="lockstep", help="the plant's pace (default: lockstep)"
    )
    compose.add_argument("--host", help="over several hosts ([hosts]): the host whose compose file to write")
    compose.set_defaults(run_command=_cmd_compose)

    replay = sub.add_parser(
        "replay", help="replay a run's MCAP into the Rerun viewer, a .rrd file, or onto Zenoh"
    )
    replay.add_argument("mcap", type=Path, help="the run's traffic.mcap")
    where = replay.add_mutually_exclusive_group(required=True)
    where.add_argument(
        "--rerun",
        nargs="?",
        const=SPAWN,
        metavar="URL",
        help="show it in a Rerun viewer spawned on this machine, or in the one at URL "
        "(rerun+http://HOST:PORT/proxy, e.g. started with `rerun --port PORT`)",
    )
    where.add_argument("--save", type=Path, help="write the Rerun recording to this .rrd file (headless)")
    where.add_argument("--zenoh", action="store_true", help="republish it on its keys at its recorded timing")
    replay.add_argument(
        "--screenshot", type=Path, help="--rerun: spawn a headless viewer, save a PNG of it here, end it"
    )
    replay.add_argument(
        "--window-size",
        type=_window_size,
        default="1600x1000",
        help="--screenshot: size of the viewer, WIDTHxHEIGHT",
    )
    replay.add_argument("--config", type=Path, help="config of the run (when the MCAP holds none)")
    replay.add_argument("--connect", help="--zenoh: router endpoint to publish through")
    replay.add_argument("--run", type=run_name_argument, help="--zenoh: publish under this run name instead")
    replay.add_argument(
        "--speed", type=float, default=1.0, help="--zenoh: time scale (0: as fast as possible)"
    )
    replay.add_argument("--wait-for", help="--zenoh: wait for this role's liveliness (e.g. logger) first")
    replay.add_argument(
        "--credentials", type=Path, help="--zenoh: the replay role's file from platoon secrets (replay.json5)"
    )
    replay.set_defaults(run_command=_cmd_replay)

    report = sub.add_parser("report", help="plots, summary.json and a one-page report.md of a recorded run")
    report.add_argument("run", type=Path, help="the run's output directory, or its traffic.mcap")
    report.add_argument("--config", type=Path, help="config of the run (when the MCAP holds none)")
    report.add_argument("--out", type=Path, help="output directory (default: <run>/report)")
    report.set_defaults(run_command=_cmd_report)

    tune = sub.add_parser("tune", help="fit the input and noise variances to a recorded run; write a config")
    tune.add_argument("run", type=Path, help="the run's output directory, or its traffic.mcap")
    tune.add_argument("--config", type=Path, help="config of the run (when the MCAP holds none)")
    tune.add_argument("--out", type=Path, help="config to write (default: <run>/tuned.toml)")
    tune.add_argument(
        "--without-truth", action="store_true", help="fit the noise from the measurements, not the truth"
    )
    tune.add_argument(
        "--monitor",
        action="store_true",
        help="turn the monitor on in the config written (its thresholds the fit's)",
    )
    tune.set_defaults(run_command=_cmd_tune)

    export = sub.add_parser(
        "export", help="export a run's MCAP for Foxglove (JSON with a JSON schema per channel)"
    )
    export.add_argument("mcap", type=Path, help="the run's traffic.mcap")
    export.add_argument("--foxglove", type=Path, required=True, help="MCAP file to write")
    export.add_argument("--config", type=Path, help="config of the run (when the MCAP holds none)")
    export.set_defaults(run_command=_cmd_export)

    network = sub.add_parser("network", help="survivable networks: check one, or design one")
    network_sub = network.add_subparsers(dest="network_command", required=True, metavar="ACTION")
    check = network_sub.add_parser(
        "check", help="connectivity, failures that break it, fixed modes, the information limit"
    )
    check.add_argument("config", help="TOML config file")
    check.add_argument("--json", action="store_true", help="print the report as JSON")
    check.set_defaults(run_command=_cmd_network_check)
    make = network_sub.add_parser(
        "design", help="the K-node and K-link connected network of least worst information limit"
    )
    make.add_argument("--vehicles", type=_positive_int, required=True)
    make.add_argument("--kappa", type=_positive_int, required=True, help="node and link connectivity")
    make.add_argument(
        "--in-degree", type=_positive_int, help="in-links a vehicle, the radio budget (default: K)"
    )
    make.add_argument(
        "--reach", type=_positive_int, help="a vehicle hears only vehicles at most this many places away"
    )
    make.add_argument("--seed", type=int, default=0, help="of the search (default 0)")
    make.add_argument("--out", type=Path, required=True, help="config file to write")
    make.add_argument(
        "--base", type=Path, default=Path("configs/paper.toml"), help="config for the other settings"
    )
    make.set_defaults(run_command=_cmd_network_design)
    return parser


def log_level(args: argparse.Namespace) -> str:
    """The platoon processes' log level: INFO, one step more verbose per ``-v``, less per ``-q``."""
    return LOG_LEVELS[min(max(1 + args.quiet - args.verbose, 0), len(LOG_LEVELS) - 1)]


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line with ``argv`` (default: ``sys.argv[1:]``); return the exit status."""
    args = _parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # for a launcher that starts itself anew
    args.log_level = log_level(args)
    try:
        return args.run_command(args)
    except DesignError as error:
        _say(f"platoon: design failed: {error}")
        return 1
    except PlatoonError as error:
        _say(f"platoon: error: {error}")
        return 2
    except StoppedBeforeOpen:  # Ctrl-C while a session was opening (platoon fault, replay --zenoh)
        _say("platoon: interrupted")
        exit_before_open(130)
    except KeyboardInterrupt:
        _say("platoon: interrupted")
        return 130


if __name__ == "__main__":
    sys.exit(main())
