"""What every lfl node shares: topic names, QoS profiles, parameters from config dataclasses,
and the init/spin/shutdown sequence that shut down cleanly in every trial here."""

from __future__ import annotations

import dataclasses
import faulthandler
import os
import signal
import sys
import threading
from pathlib import Path

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy._rclpy_pybind11 import RCLError
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_dict_from_yaml_file
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from lfl_nodes.core.config_help import field_help

TRAJECTORY_TOPIC = "lfl/trajectory"
LEARNER_PROGRESS_TOPIC = "lfl/learner_progress"
REWARD_MODEL_TOPIC = "lfl/reward_model"
OBSERVER_PROGRESS_TOPIC = "lfl/observer_progress"
TRIGGER_SERVICE = "lfl/observer/trigger_inference"
STATUS_SERVICE = "lfl/observer/status"
POLICY_STATUS_SERVICE = "lfl/observer_policy/status"

# KEEP_LAST drops chunks on bursts even when RELIABLE (measured: 918 of 2000 at depth 100).
TRAJECTORY_QOS = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE, depth=1)
# A late subscriber still gets the latest reward model.
LATCHED_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
PROGRESS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)


def overrides(**values) -> list[Parameter]:
    """Parameter overrides for constructing a node in-process (tests, the demo)."""
    return [Parameter(k, value=v) for k, v in values.items()]


def declare_config(node: Node, config_cls, overrides: dict | None = None, prefix: str = ""):
    """Declare one ROS parameter per dataclass field (same name, same default) and return the
    dataclass filled from the parameters, so ``-p key:=value`` and ``--params-file`` map 1:1.
    A field already declared by another config of the node (env_id, seed) shares its parameter;
    ``prefix`` keeps two configs with clashing meanings apart (neural_gamma vs gamma).
    The field's comment is the parameter's description (``--help``); every parameter is read-only,
    as the nodes read them once at start (a later ``set`` would be silently ignored otherwise).
    A value of the wrong type or one the config refuses raises ConfigError naming the parameter,
    as does a params file of spin_node's command line without this node's section (checked here, at
    the node's first config: before the node has done anything)."""
    if _SPIN_ARGV is not None:
        check_params_files(node, _SPIN_ARGV)
    values = {}
    helps = field_help(config_cls)
    for f in dataclasses.fields(config_cls):
        default = (overrides or {}).get(f.name, _default_of(f))
        name = prefix + f.name
        if node.has_parameter(name):
            value = node.get_parameter(name).value
        else:
            descriptor = ParameterDescriptor(description=helps.get(f.name, ""), read_only=True)
            try:
                value = node.declare_parameter(name, default, descriptor).value
            except InvalidParameterTypeException:
                given = node._parameter_overrides[name].value
                raise ConfigError(f"parameter {name}: expected a {type(default).__name__} (default {default!r}), "
                                  f"got {given!r}") from None  # fmt: skip
        if isinstance(default, float) and isinstance(value, int):
            value = float(value)
        values[f.name] = value
    try:
        return config_cls(**values)
    except ValueError as e:
        raise ConfigError(f"{config_cls.__name__}: {e}") from None


class ConfigError(ValueError):
    """A node's parameters that cannot run: wrong type, refused value, unknown name."""


def check_unknown_parameters(node: Node) -> None:
    """Refuse parameters given to the node (-p, --params-file) that it never declared: rclpy would
    ignore a typo such as fit_evry silently."""
    unknown = sorted(set(node._parameter_overrides) - set(node._parameters) - {"use_sim_time"})
    if unknown:
        raise ConfigError(f"{node.get_name()} has no parameter(s) {', '.join(unknown)} (--help lists them)")


def params_files(argv: list[str]) -> list[str]:
    """The ``--params-file`` arguments of a command line's ROS arguments."""
    ros = argv[argv.index("--ros-args") + 1 :] if "--ros-args" in argv else []
    return [b for a, b in zip(ros, ros[1:], strict=False) if a == "--params-file"]


_SPIN_ARGV: list[str] | None = None  # the command line of the node spin_node runs in this process


def check_params_files(node: Node, argv: list[str]) -> None:
    """Refuse a params file without a section for this node (nor ``/**``): rcl would apply none of
    it, silently (another node's file, a typo in the node's name, a file that is no params file)."""
    from lfl_nodes.nodes.params import ParamsFileError, params_section

    if getattr(node, "_lfl_params_checked", False):
        return
    node._lfl_params_checked = True
    for path in params_files(argv):
        errors = []
        for name in (node.get_name(), node.get_fully_qualified_name()):
            try:
                params_section(path, name)
                break
            except ParamsFileError as e:
                errors.append(e)
        else:
            raise ConfigError(str(errors[0]))


def describe_parameters(node: Node) -> str:
    """Every declared parameter with its default and description: the node's ``--help``."""
    out = [f"{node.get_name()} parameters (--ros-args -p name:=value, or --params-file FILE):"]
    for name in sorted(node._parameters):
        if name == "use_sim_time":
            continue
        p = node.get_parameter(name)
        desc = node.describe_parameter(name).description
        out.append(f"  {name} ({p.type_.name.lower()}, {p.value!r})" + (f": {desc}" if desc else ""))
    return "\n".join(out)


def _default_of(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    raise TypeError(f"config field {f.name} has no default")


# The demo waits 30 s for a node to stop; tests shorten the grace through the environment.
SHUTDOWN_GRACE_S = float(os.environ.get("LFL_SHUTDOWN_GRACE_S", "25"))
MAX_TIMER_S = 1e9  # longest timer period a parameter may ask for (rclpy holds it in int64 nanoseconds)


FASTDDS_PROFILE = Path(__file__).with_name("fastdds_profile.xml")


def apply_network_rule() -> None:
    """Automatic discovery on this host only, forced (an inherited SUBNET would multicast out of the
    machine's interface). Other hosts are reached only as named unicast peers: LFL_PEERS="h1;h2"
    becomes ROS_STATIC_PEERS. Call before the first rclpy.init: Fast DDS reads the profile once."""
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    if os.environ.get("LFL_PEERS"):
        os.environ["ROS_STATIC_PEERS"] = os.environ["LFL_PEERS"]
    # A dead reader is dropped after a 5 s lease, not Fast DDS's 20 s; a user's own profile wins.
    if not (os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE") or os.environ.get("FASTDDS_DEFAULT_PROFILES_FILE")):
        os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(FASTDDS_PROFILE)


def help_requested(argv: list[str] | None = None) -> bool:
    """Whether the command line asks for --help (before any --ros-args): a node then only declares
    its parameters, so that a missing required one does not hide the help."""
    argv = list(argv if argv is not None else sys.argv)
    user_args = argv[1 : argv.index("--ros-args")] if "--ros-args" in argv else argv[1:]
    return "--help" in user_args or "-h" in user_args


def _read_params_files(argv: list[str]) -> None:
    """Each --params-file must exist and parse: refused here, not by rcl's traceback (or its silence)."""
    for path in params_files(argv):
        if not Path(path).is_file():
            raise ConfigError(f"{path}: params file not found")
        try:
            parameter_dict_from_yaml_file(path)
        except (AttributeError, TypeError):  # rclpy's parser on a top level that is no mapping
            raise ConfigError(f"{path}: not a params file (no node sections with ros__parameters)") from None
        except Exception as e:  # yaml's errors for bad syntax, rclpy's for a malformed layout
            raise ConfigError(f"{path}: cannot read params file: {e}") from None


def _close_node(node, code: int) -> None:
    """The node's close(), then destroy_node; each step logged so that a shutdown that hangs shows where
    (print, not the logger: the context that carries /rosout may already be gone)."""
    name = node.get_name()
    print(f"[lfl] {name}: shutting down", flush=True)
    close = getattr(node, "close", None)
    if close is not None:
        close()
    print(f"[lfl] {name}: closed; destroying the node", flush=True)
    # destroy_node can block forever in DDS teardown, deaf to SIGTERM (a loaded CI host).
    # Everything it owns is already persisted (atomic files), so bound the wait and leave.
    t = threading.Thread(target=node.destroy_node, daemon=True)
    t.start()
    t.join(timeout=10)
    if t.is_alive():
        print(f"[lfl] {name}: destroy_node did not return in 10 s; exiting without it", flush=True)
        sys.stderr.flush()
        os._exit(code)


# Set by SIGINT / SIGTERM in a node's own process; _spin ends within one spin_once timeout.
_STOP = threading.Event()
_SPINNING = False


def _on_stop_signal(signum, frame) -> None:
    # rclpy's own handlers shut the context down from its C++ signal thread while the main thread is
    # still inside rcl_wait or unwinding it; under load that raced into a hang in DDS (a node that
    # ignored Ctrl-C until SIGTERM). Here the main thread alone stops: loop exit, close, shutdown.
    _STOP.set()
    if not _SPINNING:
        raise KeyboardInterrupt  # still starting: abort the start the way Ctrl-C always did


def _install_stop_signals() -> bool:
    """Our SIGINT / SIGTERM handlers in place of rclpy's; False off the main thread (rclpy's stay)."""
    if threading.current_thread() is not threading.main_thread():
        return False
    _STOP.clear()
    signal.signal(signal.SIGINT, _on_stop_signal)
    signal.signal(signal.SIGTERM, _on_stop_signal)
    return True


def _spin(node) -> int:
    """Spin ``node`` on a SingleThreadedExecutor until Ctrl-C or the node asks to stop; its exit code."""
    global _SPINNING
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    _SPINNING = True
    try:
        _spin_until_stopped(executor, node)
    finally:
        _SPINNING = False
        executor.shutdown(timeout_sec=0)
    return getattr(node, "exit_code", 0)


def _spin_until_stopped(executor, node) -> None:
    while rclpy.ok() and not _STOP.is_set() and not getattr(node, "done", False):
        try:
            executor.spin_once(timeout_sec=0.1)
        except RCLError:
            if rclpy.ok():
                raise
            break  # the context was shut down between ok() and the wait: a race, not an error


def _teardown(node, code: int) -> None:
    # Whatever hangs from here on (close, DDS teardown, atexit), the process leaves after
    # SHUTDOWN_GRACE_S with every thread's stack in its log and exit code 1. The nodes' files are
    # atomic; a recorder cut short leaves a bag that bag_recover reads. faulthandler's watchdog is a
    # C thread, so it fires even while the hang holds the GIL, until faulthandler itself is
    # finalised late in interpreter exit (C++ static destructors after that are not covered).
    faulthandler.dump_traceback_later(SHUTDOWN_GRACE_S, exit=True)
    if threading.current_thread() is threading.main_thread():
        # rclpy's handler shuts the context down at once, Python's KeyboardInterrupt comes when
        # the main thread next checks: on a loaded host that can be mid-cleanup or after it (a
        # traceback at exit). Cleanup is bounded by the watchdog above, so ignore it from here.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a kill during cleanup is a kill
    if node is not None:
        _close_node(node, code)
    if rclpy.ok():
        rclpy.shutdown()
    print("[lfl] shutdown complete", flush=True)


def spin_node(node_factory, args=None, expected: tuple[type[Exception], ...] = ()) -> int:
    """init, spin a SingleThreadedExecutor until Ctrl-C or the node asks to stop, clean up.
    For a node's own process (its main): it arms an exit watchdog for the rest of the process.
    A node that cannot start (a ValueError, or one of ``expected``) prints ``error: ...``, exit 2."""
    apply_network_rule()
    # A node that does not stop can be asked where it is: SIGUSR1 dumps every thread's stack to stderr.
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    argv = list(args if args is not None else sys.argv)
    want_help = help_requested(argv)
    global _SPIN_ARGV
    _SPIN_ARGV = argv
    try:
        _read_params_files(argv)
        own_signals = _install_stop_signals()
        options = SignalHandlerOptions.NO if own_signals else None
        rclpy.init(args=argv, signal_handler_options=options)  # RCLError on what rcl's parser alone refuses
    except (ConfigError, RCLError) as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr, flush=True)
        return 2
    node, code = None, 0
    try:
        try:
            node = node_factory()
            check_unknown_parameters(node)
            check_params_files(node, argv)
        except (ValueError, *expected) as e:  # ConfigError, the configs' own checks (__post_init__), ...
            print(f"error: {e}", file=sys.stderr, flush=True)
            code = 2
            return code
        if want_help:
            print(describe_parameters(node), flush=True)
            return code
        code = _spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        _teardown(node, code)
    return code
