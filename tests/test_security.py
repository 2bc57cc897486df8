"""The closed bus: credentials, access control per key, TLS, and floods that change nothing.

Real routers and real processes on loopback; the attackers are plain Zenoh
clients, with no credentials, with a stolen vehicle's, or (``open`` mode) none
needed.
"""

from __future__ import annotations

import base64
import json
import os
import signal
import stat
import subprocess
import sys
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec

from platoon.core.config import ConfigError, load_config
from platoon.deploy.run_files import segments
from platoon.deploy.security import (
    SecretsError,
    access_control,
    client_roles,
    credentials_path,
    grants,
    read_manifest,
    write_secrets,
)
from platoon.deploy.transport import (
    LivelinessWatch,
    SessionFiles,
    TransportError,
    check_endpoints,
    zenoh_config,
)
from platoon.deploy.wire import (
    MAX_PAYLOAD,
    Fault,
    Keys,
    LinkMessage,
    Measurement,
    Stop,
    SwitchReason,
    Topology,
    encode,
)
from platoon_logger.mcap_log import read_records, read_run_records
from platoon_logger.report import traffic_result
from platoon_logger.traffic import RunTraffic
from tests.checks import expected_counts, recorded_traffic
from tests.conftest import paper_data, simulated_reference, write_toml
from tests.launch import PlantStep, client_session, loopback_router, platoon_up, rrd_entities, wait_for_file

#: The step of the flood's stop messages: not one a real stop of these runs could have.
FORGED_STOP = 10**6


# -- the secrets on disk -----------------------------------------------------------------------


def test_secrets_are_private_files_one_per_role(fast_config, tmp_path):
    write_secrets(tmp_path / "secrets", fast_config, "run-a", tls=False)
    directory = tmp_path / "secrets"
    assert stat.S_IMODE(directory.stat().st_mode) == 0o700
    roles = ["router", *client_roles(fast_config)]
    assert roles == [
        "router",
        "plant",
        "logger",
        *(f"vehicle-{v}" for v in (1, 2, 3, 4)),
        "operator",
        "replay",
    ]
    for role in roles:
        assert stat.S_IMODE(credentials_path(directory, role).stat().st_mode) == 0o600
    users = dict(line.split(":") for line in (directory / "users.txt").read_text().splitlines())
    assert set(users) == set(roles) and len(set(users.values())) == len(roles)
    vehicle = json.loads(credentials_path(directory, "vehicle-3").read_text())
    assert vehicle["transport"]["auth"]["usrpwd"] == {"user": "vehicle-3", "password": users["vehicle-3"]}
    assert read_manifest(directory, fast_config, "run-a", "auth")["roles"] == roles


@pytest.mark.parametrize(
    ("run", "mode", "match"),
    [("run-b", "auth", "secrets for run 'run-a'"), ("run-a", "tls", "secrets for mode 'auth'")],
)
def test_secrets_for_another_run_or_mode_are_refused(fast_config, tmp_path, run, mode, match):
    write_secrets(tmp_path, fast_config, "run-a", tls=False)
    with pytest.raises(SecretsError, match=match):
        read_manifest(tmp_path, fast_config, run, mode)


def test_each_role_is_allowed_exactly_its_own_keys(fast_config):
    keys = Keys("r")
    role_grants = grants(keys, fast_config.network.vehicles)
    assert role_grants["vehicle-3"].publish == (
        "platoon/r/link/3/*",
        "platoon/r/est/3",
        "platoon/r/topology/3",
        "platoon/r/announce/3",
        "platoon/r/alarm/3",
        "platoon/r/stats/vehicle-3",
    )
    assert role_grants["vehicle-3"].token == ("platoon/r/alive/vehicle-3", "platoon/r/ready/vehicle-3")
    assert "platoon/r/plant/meas/3" in role_grants["vehicle-3"].receive
    assert "platoon/r/plant/meas/1" not in role_grants["vehicle-3"].receive
    assert role_grants["operator"].publish == ("platoon/r/control/fault",)
    assert role_grants["logger"].publish == ("platoon/r/stats/logger",)
    # Only the logger answers whether it recorded; each role's counters are its own.
    assert [role for role, grant in role_grants.items() if grant.answer] == ["logger"]
    for role, grant in role_grants.items():
        stats = [key for key in grant.publish if key.startswith("platoon/r/stats/")]
        assert stats in ([f"platoon/r/stats/{role}"], []), role
        assert not grant.token or grant.token[0] == f"platoon/r/alive/{role}", role
        assert set(grant.token[1:]) <= {f"platoon/r/ready/{role}"}, role
    # The replay puts recorded data but declares no liveliness: it cannot pose as a live vehicle.
    assert role_grants["replay"].publish == ("platoon/r/**",) and not role_grants["replay"].token


def test_the_access_rules_deny_by_default_and_name_certificates_with_tls(fast_config):
    rules = access_control(grants(Keys("r"), fast_config.network.vehicles), tls=True)
    assert rules["enabled"] and rules["default_permission"] == "deny"
    assert {rule["permission"] for rule in rules["rules"]} == {"allow"}
    subject = next(s for s in rules["subjects"] if s["id"] == "vehicle-2")
    assert subject == {"id": "vehicle-2", "usernames": ["vehicle-2"], "cert_common_names": ["vehicle-2"]}
    ids = {rule["id"] for rule in rules["rules"]}
    assert all(set(policy["rules"]) <= ids for policy in rules["policies"])


def test_tls_secrets_hold_a_certificate_per_role_from_the_run_ca(fast_config, tmp_path):
    write_secrets(tmp_path, fast_config, "run-a", tls=True)
    authority = x509.load_pem_x509_certificate((tmp_path / "ca.pem").read_bytes())
    for role in ("router", "vehicle-1", "operator"):
        tls = json.loads(credentials_path(tmp_path, role).read_text())["transport"]["link"]["tls"]
        side = "listen" if role == "router" else "connect"
        certificate = x509.load_pem_x509_certificate(base64.b64decode(tls[f"{side}_certificate_base64"]))
        assert certificate.subject.rfc4514_string() == f"CN={role}"
        assert certificate.issuer == authority.subject
        certificate.verify_directly_issued_by(authority)
        assert isinstance(certificate.public_key(), ec.EllipticCurvePublicKey)
        assert tls["enable_mtls"] is True


@pytest.mark.parametrize(
    ("endpoint", "ok"),
    [
        ("tcp/[::1]:7447", True),
        ("tls/router:7447", True),
        ("quic/127.0.0.1:7447", True),
        ("unixsock-stream//tmp/platoon.sock", True),
        ("tcp/", False),
        ("127.0.0.1:7447", False),
    ],
)
def test_endpoints_are_what_zenoh_accepts(fast_config, endpoint, ok):
    # Zenoh checks the form here, and the protocol and address when a session opens.
    config = replace(fast_config, zenoh=replace(fast_config.zenoh, router=endpoint))
    if ok:
        check_endpoints(config)
    else:
        with pytest.raises(ConfigError, match="is not a Zenoh endpoint"):
            check_endpoints(config)


def test_a_zenoh_config_file_is_the_base_and_the_platoon_keys_lie_over_it(tmp_path):
    base = tmp_path / "zenoh.json5"
    base.write_text(
        '{ // a user\'s tuning\n  mode: "peer", transport: { link: { tx: { lease: 9000 } } },\n'
        "  queries_default_timeout: 1234 }\n"
    )
    config = zenoh_config("client", 500, connect=["tcp/127.0.0.1:1"], files=SessionFiles(base))
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("transport/link/tx/lease")) == 500
    assert json.loads(config.get_json("queries_default_timeout")) == 1234
    (tmp_path / "bad.json5").write_text("{ mode: ")
    with pytest.raises(ConfigError, match=r"bad\.json5: not a Zenoh config"):
        zenoh_config("client", 500, files=SessionFiles(tmp_path / "bad.json5"))


# -- sessions at a real router ----------------------------------------------------------------


@pytest.mark.processes
def test_without_credentials_or_with_a_wrong_password_no_session_opens(fast_config, tmp_path):
    secrets = write_secrets(tmp_path / "secrets", fast_config, "run-a", tls=False)
    forged = tmp_path / "forged.json5"
    forged.write_text(json.dumps({"transport": {"auth": {"usrpwd": {"user": "vehicle-3", "password": "x"}}}}))
    with loopback_router(credentials_path(secrets, "router")) as endpoint:
        for credentials in (None, forged):
            with pytest.raises(TransportError, match=r"refused this session's credentials"):
                client_session(endpoint, credentials)
        with client_session(endpoint, credentials_path(secrets, "vehicle-3")):
            pass


@pytest.mark.processes
def test_with_tls_plain_tcp_and_another_cas_certificate_are_refused(fast_config, tmp_path):
    secrets = write_secrets(tmp_path / "secrets", fast_config, "run-a", tls=True)
    strangers = write_secrets(tmp_path / "other-ca", fast_config, "run-a", tls=True)
    with loopback_router(credentials_path(secrets, "router"), tls=True) as endpoint:
        with pytest.raises(TransportError):
            client_session(endpoint.replace("tls/", "tcp/"), credentials_path(secrets, "vehicle-1"))
        with pytest.raises(TransportError):
            client_session(endpoint, credentials_path(strangers, "vehicle-1"))  # same role, other CA
        with client_session(endpoint, credentials_path(secrets, "vehicle-1")):
            pass


@pytest.mark.processes
def test_a_process_of_a_closed_run_without_credentials_says_so(fast_config_path, fast_gain_book):
    command = [sys.executable, "-m", "vehicle_agent", "--config", str(fast_config_path), "--run", "x"]
    command += ["--id", "1", "--gains", str(fast_gain_book)]
    done = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert done.stderr.strip().endswith(
        "needs --credentials FILE (its file from `platoon secrets CONFIG --out DIR`), or set mode = 'open'"
    )


# -- floods in a real run ----------------------------------------------------------------------


def _invalid(keys: Keys, src: int, dst: int) -> list[tuple[str, bytes]]:
    """Messages on link ``src -> dst`` that no receiver may use, whoever may send them (in both
    formats a receiver reads: a state as bytes, and as a list of floats)."""
    good = {"v": 2, "k": 2, "src": src, "y": 0.0, "xhat": bytes(8 * 12), "vehicles": [1, 2, 3, 4]}
    link = keys.link(src, dst)
    return [
        (link, b"\xc1 garbage"),
        (link, msgpack.packb({**good, "v": 9})),
        (link, msgpack.packb({**good, "src": 4 if src != 4 else 2})),
        (link, msgpack.packb({**good, "xhat": np.full(12, np.nan).tobytes()})),
        (link, msgpack.packb({**good, "xhat": bytes(8 * 11)})),
        (link, msgpack.packb({**good, "v": 1, "xhat": [float("nan")] * 12})),
        (link, msgpack.packb({**good, "v": 1, "xhat": [0.0] * 11})),
        (link, msgpack.packb({**good, "v": 1})),  # format 1 with a state's bytes
        (link, msgpack.packb({**good, "k": 10**9})),
        (link, msgpack.packb({**good, "k": 1})),  # stale once step 1 is done
        (link, msgpack.packb({**good, "vehicles": [1, 2, 3, 4, 5], "xhat": bytes(8 * 15)})),
        (link, b"\x00" * (2 << 20)),
    ]


def _flood_open(keys: Keys, step: int) -> list[tuple[str, bytes]]:
    """What anyone on an open bus can send that a careful receiver still refuses."""
    good = {"v": 2, "k": 2, "src": 3, "y": 0.0, "xhat": bytes(8 * 12), "vehicles": [1, 2, 3, 4]}
    return [
        *_invalid(keys, 2, 1),
        (keys.link(3, 1), msgpack.packb(good)),  # 3 is not an in-neighbour of 1
        (keys.meas(1), msgpack.packb({"v": 2, "k": -4, "t": 0.0, "y": 1.0})),
        (keys.meas(2), b"\x00" * (2 << 20)),
        (keys.est(3), msgpack.packb({"v": 2, "k": 2, "vehicle": 1, "vehicles": [1], "xhat": bytes(24)})),
        (keys.stop, b"\xc1 garbage"),  # once ended the logger's recording, as it went by topic only
        (keys.stop, encode(Stop(FORGED_STOP))),  # well formed, but the plant is still running
        # A switch is no announcement: were it one, every vehicle would take 2 -> 1 for down.
        (
            keys.announcement(1),
            encode(Topology(step + 2, 1, "link-2-1", (1, 2, 3, 4), (), ((2, 1),), SwitchReason.BOOK)),
        ),
    ]


def _flood_as_vehicle_3(keys: Keys, step: int) -> list[tuple[str, bytes]]:
    """With vehicle 3's password: the issue's attack (well-formed messages of the next steps from the
    right senders, a stop, a fault) on keys it may not put, and garbage on its own."""
    xhat = np.zeros(12)
    return [
        *(
            (keys.link(2, 1), encode(LinkMessage(k, 2, 0.0, xhat, (1, 2, 3, 4))))
            for k in (step + 1, step + 2)
        ),
        *((keys.meas(1), encode(Measurement(k, 0.1 * k, 99.0))) for k in (step + 1, step + 2)),
        (
            keys.est(1),
            msgpack.packb(
                {"v": 2, "k": step + 1, "vehicle": 1, "vehicles": [1, 2, 3, 4], "xhat": bytes(8 * 12)}
            ),
        ),
        (keys.stop, encode(Stop(FORGED_STOP))),
        (keys.fault, encode(Fault("cut", 2, 1, 0.0, 0.0))),
        (keys.topology(1), b"\xc1 garbage"),
        (
            keys.announcement(1),
            encode(Topology(step + 2, 1, "link-2-1", (1, 2, 3, 4), (), ((2, 1),), SwitchReason.ANNOUNCE)),
        ),
        (keys.announcement(3), b"\xc1 garbage"),
        *_invalid(keys, 3, 4),
        (keys.est(3), b"\x00" * (2 << 20)),
    ]


@pytest.mark.processes
@pytest.mark.slow
@pytest.mark.parametrize("mode", ["open", "auth"])
def test_a_flood_changes_nothing_and_loses_nothing(mode, fast_gain_book, tmp_path):
    steps, run = 300, f"flood-{mode}"
    config_path = write_toml(
        tmp_path / "flood.toml", paper_data(design={"method": "h2"}, name="fast", security={"mode": mode})
    )
    arguments = ["--steps", str(steps), "--gains", str(fast_gain_book), "--run", run]
    sent: Counter = Counter()
    sent_small: Counter = Counter()  # what the router lets through at all: no larger than MAX_PAYLOAD
    flood_payloads: set[bytes] = set()
    with platoon_up(config_path, tmp_path / "out", *arguments) as up:
        started = wait_for_file(tmp_path / "out" / "run.json", up, timeout=60)
        endpoint, keys = started["endpoint"], Keys(run)
        secrets = Path(started["secrets"]) if mode == "auth" else None
        follower = credentials_path(secrets, "operator") if secrets else None
        attacker = credentials_path(secrets, "vehicle-3") if secrets else None
        with client_session(endpoint, follower) as watching, client_session(endpoint, attacker) as flooding:
            plant = PlantStep(watching, keys)
            watch = LivelinessWatch(watching, keys)
            assert watch.wait_for({"plant"}, timeout=60)
            while plant.k < 2 and up.poll() is None:  # from step 2 on, step-1 messages are stale
                time.sleep(0.01)
            flood = _flood_open if mode == "open" else _flood_as_vehicle_3
            publishers = {}
            while up.poll() is None and "plant" in watch.roles() and sum(sent.values()) < 4000:
                for key, payload in flood(keys, plant.k):
                    if key not in publishers:
                        publishers[key] = flooding.declare_publisher(
                            key, congestion_control=zenoh.CongestionControl.BLOCK
                        )
                    publishers[key].put(payload)
                    sent[key] += 1
                    sent_small[key] += len(payload) <= MAX_PAYLOAD
                    flood_payloads.add(payload)
            for publisher in publishers.values():
                publisher.undeclare()
            plant.undeclare()
            watch.undeclare()
        _, stderr = up.communicate(timeout=240)
    assert up.returncode == 0, stderr
    assert sum(sent.values()) >= 1000, sent  # the flood went on for much of the run
    config, reference = simulated_reference(config_path, fast_gain_book, steps)
    records, recovered = read_records(tmp_path / "out" / "traffic.mcap")
    assert not recovered
    traffic = RunTraffic.from_records(keys, config.network.vehicles, records)
    # The estimates are exactly the simulation's, every step to the last: no forged stop ended it.
    np.testing.assert_allclose(
        traffic_result(config, traffic).estimates, reference.estimates, rtol=0, atol=1e-9
    )
    assert traffic.last_step == steps
    # Every real message is in the log (the flood's are told by their bytes, which no real
    # message has); with access control, the forged ones on others' keys never reached it.
    real = Counter(r.topic for r in records if r.data not in flood_payloads and "/stats/" not in r.topic)
    assert real == expected_counts(config, steps, keys)
    flood = Counter(r.topic for r in records if r.data in flood_payloads)
    assert not any(len(r.data) > MAX_PAYLOAD for r in records)  # the router's size filter took them
    own = (keys.link(3, ""), keys.est(3), keys.topology(3), keys.announcement(3))
    allowed = (
        sent_small if mode == "open" else Counter({k: n for k, n in sent_small.items() if k.startswith(own)})
    )
    assert flood <= allowed and sum(flood.values()) > 0.9 * sum(allowed.values()), (flood, allowed)
    assert set(traffic.stats) == {"plant", "vehicle-1", "vehicle-2", "vehicle-3", "vehicle-4"}
    if mode == "open":
        vehicle_1 = traffic.stats["vehicle-1"]
        for why in ("malformed", "foreign", "ahead", "stale"):
            assert vehicle_1.get(f"rejected:{why}", 0) > 0, (why, vehicle_1)
        # Per link too, for its own in-links only: 3 -> 1 is no link, so no sender can add counters.
        assert vehicle_1.get(f"rejected on {keys.link(2, 1)}", 0) > 0
        assert f"rejected on {keys.link(3, 1)}" not in vehicle_1
        assert traffic.stats["plant"].get("rejected:malformed", 0) > 0  # the forged estimate of vehicle 3
        lines = [
            l
            for l in (tmp_path / "out" / "logs" / "vehicle-1.log").read_text().splitlines()
            if "rejected" in l
        ]
        assert 0 < len(lines) < 200 and any("not logged one by one" in line for line in lines), lines
    else:
        # Vehicle 1 heard of it only vehicle 3's garbage announcements (every vehicle follows
        # them), which it refused; vehicle 4 refused what vehicle 3 may send but should not.
        vehicle_1 = traffic.stats["vehicle-1"]
        assert vehicle_1.get("rejected", 0) == vehicle_1.get("rejected:malformed", 0) > 0, vehicle_1
        assert traffic.stats["vehicle-4"].get("rejected:malformed", 0) > 0


# -- a dead logger -----------------------------------------------------------------------------


@pytest.mark.processes
@pytest.mark.slow
@pytest.mark.parametrize(("pace", "steps", "kill_at"), [("lockstep", 300, 100), ("realtime", 150, 50)])
def test_a_killed_logger_is_restarted_into_a_new_segment_and_the_run_is_read_as_one(
    pace, steps, kill_at, fast_config_path, fast_gain_book, tmp_path
):
    run, out = "relog", tmp_path / "out"
    arguments = ["--steps", str(steps), "--gains", str(fast_gain_book), "--run", run, "--pace", pace]
    with platoon_up(fast_config_path, out, *arguments) as up:
        started = wait_for_file(out / "run.json", up, timeout=60)
        keys = Keys(run)
        with client_session(started["endpoint"], credentials_path(started["secrets"], "operator")) as session:
            plant = PlantStep(session, keys)
            while plant.k < kill_at and up.poll() is None:
                time.sleep(0.005)
            os.kill(json.loads((out / "processes.json").read_text())["logger"], signal.SIGKILL)
            killed_at = plant.k
            plant.undeclare()
        _, stderr = up.communicate(timeout=240)
    assert up.returncode == 0, stderr
    assert "the logger (pid" in stderr and "starting another" in stderr
    assert [path.name for path in segments(out / "traffic.mcap")] == ["traffic.mcap", "traffic-2.mcap"]
    records, recovered, gaps = read_run_records(out / "traffic.mcap")
    assert recovered and len(gaps) == 1  # the killed logger's segment was not finished
    assert f"recovered {len(records)} messages" in stderr  # every record, the logger's marks too
    traffic = recorded_traffic(out, keys, records, gaps)
    # At most a second of the run is missing: what the dead logger had not yet written, and what
    # went by until its successor listened. In real time that is 10 steps; in lockstep, where the
    # plant waits for the new logger, the steps around the kill whose messages are incomplete
    # span at most a second of the plant's clock.
    missing = [k for k in range(1, steps + 1) if any(k not in traffic.estimates[v] for v in (1, 2, 3, 4))]
    assert all(abs(k - killed_at) <= 20 for k in missing), (killed_at, missing)
    if pace == "realtime":
        assert len(missing) <= 10, missing
    elif missing:
        truth_at = {msgpack.unpackb(r.data)["k"]: r.log_time for r in records if r.topic == keys.truth}
        span = (truth_at[max(missing) + 1] - truth_at[min(missing) - 1]) / 1e9
        assert span <= 1.0, (missing, span)
    assert traffic.last_step == steps
    if pace == "lockstep":  # every step recorded is the simulation's
        config, reference = simulated_reference(fast_config_path, fast_gain_book, steps)
        deployed = traffic_result(config, traffic).estimates
        recorded = ~np.isnan(deployed).any(axis=(0, 2, 3))  # (runs, steps + 1, n, N): the steps logged
        np.testing.assert_allclose(deployed[:, recorded], reference.estimates[:, recorded], rtol=0, atol=1e-9)
    summary = json.loads((out / "summary.json").read_text())
    (gap,) = summary["logger_gaps"]
    assert gap["last_step_before"] <= gap["first_step_after"]
    assert abs(gap["last_step_before"] - killed_at) <= 20, (gap, killed_at)
    assert summary["processes"]["logger#1"]["returncode"] == -signal.SIGKILL
    # The recording the new logger wrote covers the whole run, the gap marked; so does a report.
    assert "/events/logger" in rrd_entities(out / "traffic.rrd")
    command = [sys.executable, "-m", "platoon.cli", "report", str(out)]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "no logger recorded for" in (out / "report" / "report.md").read_text()
    assert json.loads((out / "report" / "summary.json").read_text())["logger_gaps"] == [gap]


@pytest.mark.processes
def test_a_logger_frozen_past_its_lease_marks_where_the_router_closed_its_session(
    fast_config_path, fast_gain_book, tmp_path
):
    """The logger hangs for 1.5 s (SIGSTOP), three leases: the router takes it for dead.

    Its session is closed, and what the router had for it until its new session
    opened is lost: that gap must be marked where it is, said at the end and kept
    in the summary, and nothing outside it may be missing.
    """
    run, out, steps, frozen_at = "frozen", tmp_path / "out", 200, 60
    arguments = ["--steps", str(steps), "--gains", str(fast_gain_book), "--run", run, "--pace", "realtime"]
    keys = Keys(run)
    with platoon_up(fast_config_path, out, *arguments) as up:
        started = wait_for_file(out / "run.json", up, timeout=60)
        with client_session(started["endpoint"], credentials_path(started["secrets"], "operator")) as session:
            plant = PlantStep(session, keys)
            while plant.k < frozen_at and up.poll() is None:
                time.sleep(0.005)
            logger = json.loads((out / "processes.json").read_text())["logger"]
            os.kill(logger, signal.SIGSTOP)
            try:
                time.sleep(1.5)
            finally:
                os.kill(logger, signal.SIGCONT)
            plant.undeclare()
        _, stderr = up.communicate(timeout=240)
    assert up.returncode == 0, stderr
    records, recovered, gaps = read_run_records(out / "traffic.mcap")
    assert not recovered and [gap.cause for gap in gaps] == ["session"]
    traffic = recorded_traffic(out, keys, records, gaps)
    (gap,) = traffic.logger_gaps
    before, after = gap["last_step_before"], gap["first_step_after"]
    assert frozen_at <= before < after <= frozen_at + 30, gap
    # The steps lost lie in the gap (the last one before it may have lost its later messages);
    # of every other step each message is in the log.
    config = load_config(fast_config_path)
    logged = {"truth": set(traffic.truth)}
    for v in config.network.vehicles:
        logged |= {f"meas {v}": set(traffic.measurements[v]), f"est {v}": set(traffic.estimates[v])}
    missing = {name: set(range(1, steps)) - ks for name, ks in logged.items()}
    in_gap = set(range(before, after))
    assert before + 1 in missing["truth"]
    assert all(lost <= in_gap for lost in missing.values()), (gap, missing)
    assert all(steps - traffic.links[keys.link(s, d)] <= len(in_gap) for s, d in config.links)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["logger_gaps"] == [gap]
    assert f"between steps {before} and {after}" in stderr and "closed the logger's session" in stderr
    assert "logger: the router closed this process's session" in (out / "logs" / "logger.log").read_text()


@pytest.mark.processes
@pytest.mark.parametrize("endpoint", ["tcp/[::1]:0", "unixsock-stream/{tmp}/router.sock"])
def test_the_platoon_runs_over_any_endpoint_zenoh_supports(endpoint, fast_gain_book, tmp_path):
    endpoint = endpoint.format(tmp=tmp_path)
    config_path = write_toml(
        tmp_path / "ep.toml", paper_data(design={"method": "h2"}, name="fast", zenoh={"router": endpoint})
    )
    out = tmp_path / "out"
    with platoon_up(config_path, out, "--steps", "40", "--gains", str(fast_gain_book), "--run", "ep") as up:
        _, stderr = up.communicate(timeout=120)
    assert up.returncode == 0, stderr
    assert json.loads((out / "run.json").read_text())["endpoint"].startswith(endpoint.split(":0")[0])
    config, reference = simulated_reference(config_path, fast_gain_book, 40)
    records, _ = read_records(out / "traffic.mcap")
    estimates = traffic_result(
        config, RunTraffic.from_records(Keys("ep"), config.network.vehicles, records)
    ).estimates
    np.testing.assert_allclose(estimates, reference.estimates, rtol=0, atol=1e-9)
