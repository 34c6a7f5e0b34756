"""Where every vehicle of a swarm lives: its MAVLink ports and its identity.

Pure arithmetic, no sockets: ``mavquad run --instance N`` and the swarm worker
both ask :func:`addressing` and get the same answer. Ports are UDP, on one host.

Identity
--------
Vehicle ``i`` (instance, from 0) has the vehicle id ``1 + i`` (zenoh keys, the
unique AUTOPILOT_VERSION uid). MAVLink system ids are 8-bit and 0 is the
broadcast, so vehicles are grouped in MAVLink networks of 254: vehicle ``i`` is
in network ``g = i // 254`` with sysid ``1 + i % 254``. One ground station per
network sees every vehicle of it, each with a distinct sysid.

Ports
-----
Instances 0-39 use PX4 SITL's layout exactly::

    GCS link  binds 18570 + i   sends to the network's GCS port (14550 for network 0)
    API link  binds 14580 + i   sends to 14540 + i (MAVSDK, offboard scripts)

PX4's layout collides at 40 (14540 + 40 is instance 0's API port). From 40 on,
every vehicle takes three consecutive ports, starting at ``base(i)``::

    base(i) = 15000 + 3 (i - 40)      for   40 <= i < 1230   (15000 .. 18569)
    base(i) = 19000 + 3 (i - 1230)    for 1230 <= i < 5080   (19000 .. 30549)

    GCS link binds base(i), API link binds base(i) + 1 and sends to base(i) + 2.

Every network ``g >= 1`` has a ground-station port of its own, ``14700 + g``
(14701 .. 14719); network 0 keeps 14550. QGroundControl for network g listens
there. (14550 + g would not do: 14551-14579 are API destinations of instances
11-39.)

The layout holds :data:`MAX_INSTANCES` = 5080 vehicles (20 full networks) per
host. It keeps out of:

* the kernel's ephemeral range (Linux default 32768-60999; read from
  /proc/sys/net/ipv4/ip_local_port_range where it exists), from which the
  kernel picks the source port of every client socket: a vehicle bound there
  could steal, or be stolen, a port at random. :func:`addressing` refuses an
  instance with a port in that range (:class:`LayoutError`);
* privileged ports (below 1024);
* PX4 SITL's ports for its instances 0-39 (:data:`PX4_PORT_RANGES`: GCS,
  API, payload and gimbal links), so real PX4 SITL vehicles and mavquad
  vehicles from 40 up can share a host;
* 14550 and every network's GCS port: no vehicle binds a port that some
  vehicle sends to.

:func:`check_layout` verifies all of this for a whole swarm.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

# ---- PX4 SITL (instances 0-39) ----------------------------------------------

PX4_INSTANCES = 40              # PX4's own layout collides from here on
GCS_BIND_PORT = 18570           # + instance
GCS_DESTINATION_PORT = 14550    # QGroundControl, mavproxy.py: network 0
API_BIND_PORT = 14580           # + instance
API_DESTINATION_PORT = 14540    # + instance: MAVSDK, offboard scripts

# Every UDP port PX4 SITL (px4-rc.mavlink) opens or sends to for its instances
# 0-39, inclusive ranges: gimbal local/remote, payload remote/local, API
# destination + GCS destination + API local, GCS local.
PX4_PORT_RANGES: tuple[tuple[int, int], ...] = (
    (13030, 13069), (13280, 13319), (14030, 14069), (14280, 14319), (14540, 14619), (18570, 18609),
)

# ---- beyond PX4 ---------------------------------------------------------------

PORTS_PER_VEHICLE = 3           # GCS bind, API bind, API destination
# (first instance, first port) of each block of consecutive vehicles
SEGMENTS: tuple[tuple[int, int], ...] = ((PX4_INSTANCES, 15000), (1230, 19000))

NETWORK_SIZE = 254              # sysids 1..254 per MAVLink network
NETWORK_GCS_PORT_BASE = 14700   # network g >= 1 sends its GCS links to 14700 + g
MAX_NETWORKS = 20
MAX_INSTANCES = MAX_NETWORKS * NETWORK_SIZE   # 5080

PRIVILEGED_BELOW = 1024
LINUX_DEFAULT_EPHEMERAL = (32768, 60999)
EPHEMERAL_RANGE_FILE = Path("/proc/sys/net/ipv4/ip_local_port_range")


class LayoutError(ValueError):
    """An instance the layout cannot place, or a layout that would collide."""


@dataclass(frozen=True, slots=True)
class VehicleAddressing:
    """One vehicle's identity and ports (see the module docstring for the formulas).

    ``*_bind`` are ports this vehicle binds; ``*_dest`` ports it sends to. The
    host is not part of the layout (links bind loopback unless told otherwise).
    """

    instance: int
    vehicle_id: int     # 1 + instance: zenoh keys, AUTOPILOT_VERSION uid
    sysid: int          # 1 + instance % 254
    network: int        # instance // 254
    gcs_bind: int
    api_bind: int
    gcs_dest: int
    api_dest: int

    def __post_init__(self) -> None:
        if self.vehicle_id != 1 + self.instance or not 1 <= self.sysid <= NETWORK_SIZE:
            raise LayoutError(f"instance {self.instance}: inconsistent ids (vehicle_id {self.vehicle_id}, sysid {self.sysid})")
        for name in ("gcs_bind", "api_bind", "gcs_dest", "api_dest"):
            port = getattr(self, name)
            if not PRIVILEGED_BELOW <= port <= 65535:
                raise LayoutError(f"instance {self.instance}: {name} {port} is not an unprivileged port")

    @property
    def bound_ports(self) -> tuple[int, int]:
        return self.gcs_bind, self.api_bind

    @property
    def destinations(self) -> tuple[int, int]:
        return self.gcs_dest, self.api_dest

    def ports(self) -> dict[str, int]:
        """Role -> port, e.g. for a manifest or an error message."""
        return {"gcs_bind": self.gcs_bind, "api_bind": self.api_bind,
                "gcs_dest": self.gcs_dest, "api_dest": self.api_dest}


def network_of(instance: int) -> int:
    return instance // NETWORK_SIZE


def sysid_of(instance: int) -> int:
    return 1 + instance % NETWORK_SIZE


def network_gcs_port(network: int) -> int:
    """Where the GCS links of one MAVLink network send: 14550 for network 0, 14700 + g after."""
    if not 0 <= network < MAX_NETWORKS:
        raise LayoutError(f"network must be 0..{MAX_NETWORKS - 1}, got {network}")
    return GCS_DESTINATION_PORT if network == 0 else NETWORK_GCS_PORT_BASE + network


def _base_port(instance: int) -> int:
    for first, port in reversed(SEGMENTS):
        if instance >= first:
            return port + PORTS_PER_VEHICLE * (instance - first)
    raise AssertionError("instances below 40 use PX4's layout")


@functools.lru_cache(maxsize=4)
def ephemeral_port_range(path: Path = EPHEMERAL_RANGE_FILE) -> tuple[int, int]:
    """The kernel's ephemeral port range (inclusive); Linux's default where the
    file does not exist or cannot be read. Read once per process."""
    try:
        low, high = (int(x) for x in path.read_text().split())
    except (OSError, ValueError):
        return LINUX_DEFAULT_EPHEMERAL
    return low, high


def addressing(instance: int, *, ephemeral: tuple[int, int] | None = None) -> VehicleAddressing:
    """Vehicle ``instance``'s identity and ports. ``ephemeral``: the kernel's
    ephemeral range to keep out of (default: this host's). LayoutError for an
    instance out of range or one whose ports fall into the ephemeral range."""
    if isinstance(instance, bool) or not isinstance(instance, int):
        raise LayoutError(f"instance must be an integer, got {instance!r}")
    if not 0 <= instance < MAX_INSTANCES:
        raise LayoutError(f"instance must be 0..{MAX_INSTANCES - 1}, got {instance}")
    network = network_of(instance)
    if instance < PX4_INSTANCES:
        gcs_bind, api_bind, api_dest = GCS_BIND_PORT + instance, API_BIND_PORT + instance, API_DESTINATION_PORT + instance
    else:
        base = _base_port(instance)
        gcs_bind, api_bind, api_dest = base, base + 1, base + 2
    a = VehicleAddressing(
        instance=instance, vehicle_id=1 + instance, sysid=sysid_of(instance), network=network,
        gcs_bind=gcs_bind, api_bind=api_bind, gcs_dest=network_gcs_port(network), api_dest=api_dest,
    )
    low, high = ephemeral_port_range() if ephemeral is None else ephemeral
    for role, port in a.ports().items():
        if low <= port <= high:
            raise LayoutError(
                f"instance {instance}: its {role} port {port} is in the kernel's ephemeral port range "
                f"{low}-{high} ({EPHEMERAL_RANGE_FILE}), where any client socket may take it; "
                f"run fewer instances or move the ephemeral range above {port}"
            )
    return a


def _in_px4_ranges(port: int) -> bool:
    return any(lo <= port <= hi for lo, hi in PX4_PORT_RANGES)


def check_layout(count: int, *, ephemeral: tuple[int, int] | None = None) -> list[VehicleAddressing]:
    """Check instances 0..count-1 together and return their addressing.

    Raises LayoutError naming the first problem: two vehicles binding the same
    port, a bound port that some vehicle (or a network's ground station) sends
    to, a port in the ephemeral range, a privileged port, or a vehicle from 40
    on (or a network port) inside PX4 SITL's ports.
    """
    if not 0 <= count <= MAX_INSTANCES:
        raise LayoutError(f"a swarm on one host holds 0..{MAX_INSTANCES} vehicles, not {count}")
    swarm = [addressing(i, ephemeral=ephemeral) for i in range(count)]   # (each checks the ephemeral range)
    bound: dict[int, str] = {}
    destinations: dict[int, str] = {}
    for a in swarm:
        for role, port in (("GCS", a.gcs_bind), ("API", a.api_bind)):
            if port in bound:
                raise LayoutError(f"instance {a.instance} binds {port} ({role}), already bound by {bound[port]}")
            bound[port] = f"instance {a.instance} ({role})"
        destinations.setdefault(a.gcs_dest, f"network {a.network}'s ground station")
        destinations.setdefault(a.api_dest, f"instance {a.instance}'s API client")
    for port, who in destinations.items():
        if port in bound:
            raise LayoutError(f"port {port} is bound by {bound[port]} but is where {who} listens")
    for a in swarm[PX4_INSTANCES:]:
        for role, port in a.ports().items():
            if _in_px4_ranges(port) and port != GCS_DESTINATION_PORT:
                raise LayoutError(f"instance {a.instance}: {role} {port} is one of PX4 SITL's ports")
    return swarm
