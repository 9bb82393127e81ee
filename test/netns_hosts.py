"""Several "hosts" on one machine for many-machine DDS tests: Linux network namespaces on a private bridge.

:class:`NetnsHosts` makes K host namespaces and one bridge namespace. Each host has ``lo`` and one
veth (``veth0``) whose peer (``port<i>``) sits in the bridge namespace on ``br0``; the hosts get
addresses on a private /24 and a multicast route, so Fast DDS discovery (multicast 239.255.0.1) and
data (unicast UDP) flow between hosts and nowhere else: nothing links these namespaces to an
interface of the machine, and no namespace has a default route. This is the many-machine test of
issue 13 part 4 (groups and learner on different hosts of one ROS domain) made with hosts the test
owns.

Processes started with :meth:`NetnsHosts.popen` run under ``ip netns exec <host>`` with
``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` (discovery on the host's subnet, as on a real LAN) and
``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``. Processes of one kernel share ``/dev/shm`` across network
namespaces, and Fast DDS's default transports (shared memory + UDPv4) use shared memory with any
peer whose host id equals its own; that id is a 16-bit hash of the IPv4 addresses a process sees,
so distinct host addresses normally keep the hosts apart, but a hash collision would carry data
around the veths. UDPv4 alone makes every byte between hosts cross the veths, where
:meth:`NetnsHosts.counters` reads it.

Namespace names carry the creating process's pid (``imxnet<pid>-<seq>-h<i>``, ``...-br``), so runs
of several agents or test workers never collide, and a run killed before its teardown is recognised
(its pid is gone) and cleaned by the next one. Teardown stops every process started in the
namespaces and deletes them, on success, failure and KeyboardInterrupt alike (and at interpreter
exit as a last resort).

Usage (or the :func:`netns_hosts` fixture: ``from netns_hosts import netns_hosts`` in a test module)::

    with NetnsHosts(3, domain) as hosts:
        talker = hosts.popen(0, [sys.executable, 'talker.py'], stdout=subprocess.PIPE)
        ...
        assert hosts.leakage_problems() == []
        hosts.stop(talker)
"""
from __future__ import annotations

import atexit
import itertools
import json
import os
import re
import shutil
import signal
import subprocess
import time
from typing import Iterable, Mapping, Sequence

import pytest

PREFIX = 'imxnet'
HOST_IF = 'veth0'
BRIDGE_IF = 'br0'
MULTICAST_NET = '224.0.0.0/4'
SUBNET_BASE = '10.213'

_SEQUENCE = itertools.count()
_availability: str | None | bool = False   # False: not probed yet; None: available; str: why not


class NetnsError(RuntimeError):
    """An ``ip`` command that builds or inspects the hosts failed (the message has its stderr)."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    """Run ``ip ARGS`` and return it; raise :class:`NetnsError` with stderr on failure when ``check``."""
    proc = subprocess.run(['ip', *args], capture_output=True, text=True, stdin=subprocess.DEVNULL)
    if check and proc.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)}: {proc.stderr.strip() or f'exit {proc.returncode}'}")
    return proc


def _ip_json(*args: str):
    """Parsed output of ``ip -j ARGS`` (``[]`` for an empty answer)."""
    out = _ip('-j', *args).stdout.strip()
    return json.loads(out) if out else []


def list_netns() -> list[str]:
    """Names of every network namespace ``ip netns`` knows (``ip netns list``)."""
    proc = _ip('netns', 'list', check=False)
    if proc.returncode != 0:
        return []
    return [line.split()[0] for line in proc.stdout.splitlines() if line.strip()]


def netns_unavailable_reason() -> str | None:
    """Why these hosts cannot be made here (not root, no ``ip``, no netns/veth/bridge), or None.

    Probed once per process by making and deleting a throwaway namespace holding a veth pair and a
    bridge, what :class:`NetnsHosts` needs: when this returns None, a setup error of
    :class:`NetnsHosts` is a real failure, not a missing capability.
    """
    global _availability
    if _availability is not False:
        return _availability
    reason = None
    if os.name != 'posix' or not hasattr(os, 'geteuid') or os.geteuid() != 0:
        reason = 'network namespaces need root'
    elif shutil.which('ip') is None:
        reason = 'the ip command (iproute2) is not installed'
    else:
        probe = f'{PREFIX}{os.getpid()}-probe'
        try:
            _ip('netns', 'add', probe)
            try:
                _ip('-n', probe, 'link', 'add', 'probe0', 'type', 'veth', 'peer', 'name', 'probe1')
                _ip('-n', probe, 'link', 'add', 'probebr', 'type', 'bridge')
            finally:
                _ip('netns', 'del', probe, check=False)
        except NetnsError as exc:
            reason = f'ip netns is unavailable: {exc}'
    _availability = reason
    return reason


def require_netns() -> None:
    """``pytest.skip`` with the reason when :func:`netns_unavailable_reason` says these hosts cannot be made."""
    reason = netns_unavailable_reason()
    if reason is not None:
        pytest.skip(reason)


def _pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists (the owner test of a namespace name)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _kill_pids_in(namespace: str) -> None:
    """SIGKILL, by PID, every process still running inside ``namespace`` (``ip netns pids``)."""
    proc = _ip('netns', 'pids', namespace, check=False)
    for word in proc.stdout.split():
        try:
            os.kill(int(word), signal.SIGKILL)
        except (ValueError, ProcessLookupError):
            pass


def _delete_netns(names: Iterable[str]) -> None:
    """Kill what still runs inside each namespace, then delete them (missing ones are ignored)."""
    names = list(names)
    for name in names:
        _kill_pids_in(name)
    for name in names:
        _ip('netns', 'del', name, check=False)


def clean_stale(prefix: str = PREFIX) -> list[str]:
    """Delete namespaces named ``<prefix><pid>-...`` whose creating process is gone; return their names.

    A run killed with SIGKILL cannot tear down; its namespaces (and any process left inside them)
    are removed here. Namespaces of live processes (another worker's or agent's run) are untouched.
    """
    pattern = re.compile(rf'^{re.escape(prefix)}(\d+)-')
    stale = [name for name in list_netns()
             if (m := pattern.match(name)) and not _pid_alive(int(m.group(1)))]
    _delete_netns(stale)
    return stale


def stop_process(proc: subprocess.Popen, timeout: float = 10.0) -> int:
    """Stop ``proc`` by its PID: SIGINT to its process group, SIGKILL after ``timeout`` s; its exit code.

    ``ip netns exec`` and ``env`` exec the command, so the PID is the command's own;
    :meth:`NetnsHosts.popen` starts it in a session of its own, so the group holds it and its
    children only.
    """
    return stop_processes([proc], timeout)[0]


def _signal_session(proc: subprocess.Popen, sig: int) -> bool:
    """``sig`` to the session of ``proc`` if it still runs (by its PID); whether it was sent."""
    if proc.poll() is not None:
        return False
    try:
        os.killpg(proc.pid, sig)
    except ProcessLookupError:
        return False
    return True


def stop_processes(procs: Sequence[subprocess.Popen], timeout: float = 10.0) -> list[int]:
    """:func:`stop_process` for several at once: SIGINT to all, one shared ``timeout``, then SIGKILL; exit codes."""
    for proc in procs:
        _signal_session(proc, signal.SIGINT)
    deadline = time.monotonic() + timeout
    for proc in procs:
        try:
            proc.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
    for proc in procs:
        if proc.poll() is None:
            _signal_session(proc, signal.SIGKILL)
            proc.wait(5.0)
    return [proc.returncode for proc in procs]


class NetnsHosts:
    """K hosts (network namespaces) on a private bridge of their own, for DDS across "machines".

    Parameters
    ----------
    count : int
        Number of hosts, 1..250. Host ``i`` has address ``10.213.<run>.<i+1>/24`` on ``veth0``.
    domain : int
        ROS_DOMAIN_ID that :meth:`popen` gives every process (``env_extra`` may override it).
    transports : str
        ``FASTDDS_BUILTIN_TRANSPORTS`` for processes in the hosts; ``'UDPv4'`` keeps Fast DDS off
        shared memory so that host-to-host traffic really crosses the veths.
    home : str, optional
        HOME for the processes (rclpy needs one for its log directory); default the caller's HOME.
    multicast : bool
        Whether the bridge carries multicast. With False its ports flood no multicast
        (``mcast_flood off``) and hosts get no multicast route, as on a network that drops
        multicast: peers then find each other only through unicast (``ROS_STATIC_PEERS`` or a
        Fast DDS discovery server, ``ROS_DISCOVERY_SERVER``). A route alone would not do: Fast DDS
        sends multicast with the outgoing interface set on the socket.

    Attributes
    ----------
    names : list of str
        The host namespaces, index ``i`` is host ``i``.
    bridge : str
        The bridge namespace (``br0`` and one ``port<i>`` per host, no addresses).
    addresses : list of str
        Host ``i``'s IPv4 address (no prefix length).
    """

    def __init__(self, count: int, domain: int, *, transports: str = 'UDPv4', home: str | None = None,
                 multicast: bool = True):
        if not isinstance(count, int) or not 1 <= count <= 250:
            raise ValueError(f'count must be an int in 1..250, got {count!r}')
        if not isinstance(domain, int) or not 0 <= domain <= 232:
            raise ValueError(f'domain must be a ROS_DOMAIN_ID in 0..232, got {domain!r}')
        self.count = count
        self.domain = domain
        self.transports = transports
        self.multicast = bool(multicast)
        self.home = home or os.environ.get('HOME') or os.getcwd()
        seq = next(_SEQUENCE)
        stem = f'{PREFIX}{os.getpid()}-{seq}'
        self.names = [f'{stem}-h{i}' for i in range(count)]
        self.bridge = f'{stem}-br'
        self.run_octet = 1 + (os.getpid() + seq) % 250
        self.subnet = f'{SUBNET_BASE}.{self.run_octet}.0/24'
        self.addresses = [f'{SUBNET_BASE}.{self.run_octet}.{i + 1}' for i in range(count)]
        self._made: list[str] = []
        self._procs: list[subprocess.Popen] = []
        self._root_links_before: set[str] = set()
        self._closed = True

    # -- lifecycle ---------------------------------------------------------------------------
    def __enter__(self) -> 'NetnsHosts':
        require_netns()
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self) -> None:
        """Clean stale namespaces of killed runs, then build the bridge and the hosts."""
        clean_stale()
        self._root_links_before = set(self.links(None))
        self._closed = False
        atexit.register(self.close)
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    def _build(self) -> None:
        for name in (self.bridge, *self.names):
            _ip('netns', 'add', name)
            self._made.append(name)
        br = ('-n', self.bridge)
        _ip(*br, 'link', 'set', 'lo', 'up')
        # No IGMP snooping: without a querier the bridge floods multicast like a plain switch.
        _ip(*br, 'link', 'add', BRIDGE_IF, 'type', 'bridge', 'mcast_snooping', '0')
        _ip(*br, 'link', 'set', BRIDGE_IF, 'up')
        for i, host in enumerate(self.names):
            port = f'port{i}'
            # Both ends are created directly in their namespaces: nothing appears in the root one.
            _ip(*br, 'link', 'add', port, 'type', 'veth', 'peer', 'name', HOST_IF, 'netns', host)
            _ip(*br, 'link', 'set', port, 'master', BRIDGE_IF, 'up')
            if not self.multicast:
                _ip(*br, 'link', 'set', port, 'type', 'bridge_slave', 'mcast_flood', 'off')
            hn = ('-n', host)
            _ip(*hn, 'link', 'set', 'lo', 'up')
            _ip(*hn, 'addr', 'add', f'{self.addresses[i]}/24', 'dev', HOST_IF)
            _ip(*hn, 'link', 'set', HOST_IF, 'up')
            if self.multicast:
                _ip(*hn, 'route', 'add', MULTICAST_NET, 'dev', HOST_IF)

    def close(self) -> None:
        """Stop every process started here (SIGINT, then SIGKILL), kill leftovers inside, delete the namespaces."""
        if self._closed:
            return
        self._closed = True
        stop_processes(self._procs, timeout=5.0)
        _delete_netns(self._made)
        self._made = []
        atexit.unregister(self.close)

    # -- processes ---------------------------------------------------------------------------
    def host_env(self, env_extra: Mapping[str, str] | None = None) -> dict[str, str]:
        """The variables a host process gets on top of the caller's environment (PATH, PYTHONPATH...).

        Discovery range SUBNET (the host's /24, as on a LAN), the domain, UDPv4-only Fast DDS,
        no static peers, HOME; ``env_extra`` overrides any of them.
        """
        env = {
            'ROS_DOMAIN_ID': str(self.domain),
            'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET',
            'ROS_STATIC_PEERS': '',
            'FASTDDS_BUILTIN_TRANSPORTS': self.transports,
            'HOME': self.home,
            'PYTHONUNBUFFERED': '1',
        }
        env.update({str(k): str(v) for k, v in (env_extra or {}).items()})
        return env

    def command(self, index: int, argv: Sequence[str], env_extra: Mapping[str, str] | None = None) -> list[str]:
        """``ip netns exec <host> env K=V... argv``: the command line :meth:`popen` runs."""
        host = self.names[self._index(index)]
        if not argv:
            raise ValueError('argv must name a command')
        assignments = [f'{k}={v}' for k, v in self.host_env(env_extra).items()]
        return ['ip', 'netns', 'exec', host, 'env', *assignments, *map(str, argv)]

    def popen(self, index: int, argv: Sequence[str], env_extra: Mapping[str, str] | None = None,
              **popen_kwargs) -> subprocess.Popen:
        """Start ``argv`` on host ``index`` in a session of its own; stop it with :meth:`stop` (or at teardown).

        The child inherits this process's environment (the project's PATH, PYTHONPATH,
        AMENT_PREFIX_PATH, LD_LIBRARY_PATH and the wheels' bootstrap flag together), with
        :meth:`host_env` and ``env_extra`` on top. ``popen_kwargs`` go to :class:`subprocess.Popen`
        (stdout, stderr, text, cwd...).
        """
        if self._closed:
            raise RuntimeError('NetnsHosts is not open: use it as a context manager')
        popen_kwargs.setdefault('stdin', subprocess.DEVNULL)
        popen_kwargs.setdefault('env', dict(os.environ))
        popen_kwargs['start_new_session'] = True
        proc = subprocess.Popen(self.command(index, argv, env_extra), **popen_kwargs)
        self._procs.append(proc)
        return proc

    @staticmethod
    def stop(proc: subprocess.Popen, timeout: float = 10.0) -> int:
        """:func:`stop_process`: SIGINT, then SIGKILL after ``timeout`` s; the exit code."""
        return stop_process(proc, timeout)

    # -- inspection --------------------------------------------------------------------------
    def _index(self, index: int) -> int:
        if not isinstance(index, int) or not 0 <= index < self.count:
            raise ValueError(f'host index must be in 0..{self.count - 1}, got {index!r}')
        return index

    def _ns_args(self, namespace: str | None) -> tuple[str, ...]:
        return () if namespace is None else ('-n', namespace)

    def links(self, namespace: str | None) -> list[str]:
        """Interface names in ``namespace`` (None: the machine's own, root namespace)."""
        return [link['ifname'] for link in _ip_json(*self._ns_args(namespace), 'link', 'show')]

    def counters(self, index: int) -> dict[str, int]:
        """Host ``index``'s veth counters: ``rx_bytes``, ``tx_bytes``, ``rx_packets``, ``tx_packets``.

        Read from the kernel inside the host namespace (``ip -s link``, the same numbers as
        ``/sys/class/net/veth0/statistics`` there).
        """
        host = self.names[self._index(index)]
        (link,) = _ip_json('-n', host, '-s', 'link', 'show', 'dev', HOST_IF)
        stats = link['stats64']
        return {'rx_bytes': stats['rx']['bytes'], 'tx_bytes': stats['tx']['bytes'],
                'rx_packets': stats['rx']['packets'], 'tx_packets': stats['tx']['packets']}

    def leakage_problems(self) -> list[str]:
        """Every way these hosts could reach beyond their bridge; ``[]`` when they cannot.

        Checks: each host has exactly ``lo`` and ``veth0``, whose peer is in the bridge namespace;
        the bridge namespace has exactly ``lo``, ``br0`` and the K ports, all enslaved to ``br0``,
        and no address; no namespace has a default route (IPv4 or IPv6); host addresses are only
        on the private subnet; the root namespace gained no interface since :meth:`open`.
        """
        problems = []
        for i, host in enumerate(self.names):
            links = _ip_json('-n', host, 'link', 'show')
            names = sorted(link['ifname'] for link in links)
            if names != sorted(['lo', HOST_IF]):
                problems.append(f'host {i} ({host}) has interfaces {names}, expected lo and {HOST_IF}')
            for link in links:
                if link['ifname'] == HOST_IF:
                    peer_ns = _peer_namespace(host, link)
                    if peer_ns != self.bridge:
                        problems.append(f'host {i} {HOST_IF} peer is in {peer_ns!r}, not the bridge namespace')
            for addr in _ip_json('-n', host, '-4', 'addr', 'show'):
                for info in addr.get('addr_info', []):
                    if addr['ifname'] == 'lo':
                        if not info['local'].startswith('127.'):
                            problems.append(f'host {i} lo has {info["local"]}')
                    elif info['local'] != self.addresses[i] or info['prefixlen'] != 24:
                        problems.append(f'host {i} has address {info["local"]}/{info["prefixlen"]}')
        bridge_links = _ip_json('-n', self.bridge, 'link', 'show')
        names = sorted(link['ifname'] for link in bridge_links)
        expected = sorted(['lo', BRIDGE_IF, *(f'port{i}' for i in range(self.count))])
        if names != expected:
            problems.append(f'bridge namespace has interfaces {names}, expected {expected}')
        for link in bridge_links:
            if link['ifname'].startswith('port') and link.get('master') != BRIDGE_IF:
                problems.append(f'bridge port {link["ifname"]} is not on {BRIDGE_IF}')
        for addr in _ip_json('-n', self.bridge, '-4', 'addr', 'show'):
            if addr['ifname'] != 'lo' and addr.get('addr_info'):
                problems.append(f'bridge namespace {addr["ifname"]} has an IPv4 address')
        for ns in (*self.names, self.bridge):
            for family in ('-4', '-6'):
                if _ip_json('-n', ns, family, 'route', 'show', 'default'):
                    problems.append(f'{ns} has a default route ({family})')
        gained = set(self.links(None)) - self._root_links_before
        if gained:
            problems.append(f'the root namespace gained interfaces {sorted(gained)}')
        return problems


def _peer_namespace(host: str, link: dict) -> str | None:
    """Name of the namespace holding the peer of veth ``link`` seen from ``host`` (via its link-netnsid)."""
    nsid = link.get('link_netnsid')
    if nsid is None:
        return host   # the peer is in the same namespace
    for ns in _ip_json('-n', host, 'netns', 'list-id'):
        if ns.get('nsid') == nsid:
            return ns.get('name')
    return None


@pytest.fixture
def netns_hosts():
    """Factory fixture: ``netns_hosts(count, domain, **options)`` returns an open :class:`NetnsHosts`.

    Skips the test when network namespaces are unavailable; every host set it made is torn down
    after the test, whatever its outcome.
    """
    require_netns()
    made: list[NetnsHosts] = []

    def make(count: int, domain: int, **options) -> NetnsHosts:
        hosts = NetnsHosts(count, domain, **options)
        made.append(hosts)
        hosts.open()
        return hosts

    try:
        yield make
    finally:
        for hosts in reversed(made):
            hosts.close()
