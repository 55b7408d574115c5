"""Multi-host over DDS, tested only inside two network namespaces that the test creates and removes,
joined by a veth pair and with no route to the host's interfaces: a learner in one "host" and an
observer with observer_policy in the other find each other only as named unicast peers
(LFL_PEERS), and not at all without them (discovery stays on each namespace's loopback)."""

import os
import shutil
import signal
import subprocess
import uuid

import pytest
from conftest import ROOT


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


def _can_make_namespaces() -> bool:
    if os.geteuid() != 0 or shutil.which("ip") is None:
        return False
    name = f"lflprobe{uuid.uuid4().hex[:6]}"
    try:
        _ip("netns", "add", name)
    except (subprocess.CalledProcessError, OSError):
        return False
    _ip("netns", "del", name)
    return True


pytestmark = pytest.mark.skipif(not _can_make_namespaces(), reason="needs root and ip netns")


@pytest.fixture
def two_hosts():
    """Namespaces a (10.231.7.1) and b (10.231.7.2) on one veth pair; removed afterwards."""
    tag = uuid.uuid4().hex[:6]
    a, b = f"lfla{tag}", f"lflb{tag}"
    _ip("netns", "add", a)
    _ip("netns", "add", b)
    try:
        _ip("link", "add", f"va{tag}", "netns", a, "type", "veth", "peer", "name", f"vb{tag}", "netns", b)
        for ns, dev, addr in ((a, f"va{tag}", "10.231.7.1/24"), (b, f"vb{tag}", "10.231.7.2/24")):
            _ip("-n", ns, "addr", "add", addr, "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        for ns, dev in ((a, f"va{tag}"), (b, f"vb{tag}")):  # in each "host": no way out but the veth
            routes = subprocess.run(["ip", "-n", ns, "route"], capture_output=True, text=True, check=True).stdout
            assert len(routes.splitlines()) == 1 and "default" not in routes, (ns, routes)
            assert routes.startswith("10.231.7.0/24 ") and f" dev {dev} " in routes, (ns, routes)  # its own /24
            links = subprocess.run(["ip", "-n", ns, "-o", "link"], capture_output=True, text=True, check=True).stdout
            names = sorted(line.split(":")[1].strip().split("@")[0] for line in links.splitlines())
            assert names == sorted(["lo", dev]), (ns, names)  # none of the host's interfaces
        yield {"a": (a, "10.231.7.1"), "b": (b, "10.231.7.2")}
    finally:
        _ip("netns", "del", a)  # takes the veth pair with it
        _ip("netns", "del", b)


def _in(ns: str, peers: str, *argv: str) -> list[str]:
    # UDP only: shared memory (one /dev/shm for both namespaces) must not carry what the network cannot.
    env = ["env", "FASTDDS_BUILTIN_TRANSPORTS=UDPv4"] + ([f"LFL_PEERS={peers}"] if peers else [])
    return ["ip", "netns", "exec", ns, *env, str(ROOT / "scripts/ros2"), "run", "lfl_nodes", *argv]


def test_the_pipeline_on_two_hosts_meets_only_as_unicast_peers(two_hosts, processes, tmp_path):
    """The grid-world pipeline across the veth: the learner's chunks reach the observer, whose
    models reach observer_policy, whose status is then read from the learner's host."""
    (ns_a, ip_a), (ns_b, ip_b) = two_hosts["a"], two_hosts["b"]
    learner_args = ("learner", "--ros-args", "-p", "env_id:=gridworld", "-p", "trajectory_length:=200",
                    "-p", "improvements:=2")  # fmt: skip
    # Without peers each side's discovery stays on its own loopback: the learner waits for nobody.
    alone = processes.start(_in(ns_b, "", "observer", "--ros-args", "-p", f"output_dir:={tmp_path / 'o1'}"), "o1")
    lonely = processes.start(_in(ns_a, "", *learner_args), "lonely")
    with pytest.raises(subprocess.TimeoutExpired):
        lonely.wait(timeout=15)
    for p in (lonely, alone):
        p.send_signal(signal.SIGINT)
        processes.wait(p, timeout=30)
    assert "complete (" not in processes.log(alone)  # no "policy k complete (N steps)"
    # With each other as peers: the chunks cross the veth pair, the observer fits on them and
    # observer_policy, beside it, acts on each model.
    observer = processes.start(_in(ns_b, ip_a, "observer", "--ros-args", "-p", f"output_dir:={tmp_path / 'o2'}"),
                               "observer")  # fmt: skip
    policy = processes.start(_in(ns_b, ip_a, "observer_policy"), "observer_policy")
    learner = processes.start(_in(ns_a, ip_b, *learner_args), "learner")
    assert processes.wait(learner, timeout=120) == 0, processes.log(learner) + processes.log(observer)
    processes.wait_for_line(observer, "policy 2 complete", timeout=30)
    processes.wait_for_line(observer, "reward model v", timeout=60)
    processes.wait_for_line(policy, "observer J = ", timeout=60)  # a model taken, its progress published
    # Its status, asked from the learner's host: a service call across the veth.
    status = processes.start(_in(ns_a, ip_b, "observer_status", "--policy", "--timeout", "30"), "status")
    assert processes.wait(status, timeout=60) == 0, processes.log(status)
    out = processes.log(status)
    version = int(out.split("reward model version: ")[1].split()[0])
    assert version >= 1 and "accepted reward models: " in out and "refused: " in out, out
    assert int(out.split("progress messages: ")[1].split()[0]) >= 1, out
    for p in (policy, observer):
        p.send_signal(signal.SIGINT)
        assert processes.wait(p, timeout=30) == 0, processes.log(p)
    assert "done: 3 policies published" in processes.log(learner)
    assert "Traceback" not in processes.log(policy) + processes.log(observer)
