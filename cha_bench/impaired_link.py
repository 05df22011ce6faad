"""A point-to-point IPv4 link between two network namespaces with delay, random loss and cuts.

The kernel of these machines has no netem qdisc (`tc qdisc add ... netem` answers "Specified
qdisc kind is unknown"), so the link is emulated in user space: one TUN device in each namespace
(created from a short-lived thread that entered the namespace), and a forwarding thread that reads
each IP packet from one device and writes it to the other after `delay_s`, dropping a fraction
`loss` at random (independently per packet and direction), or every packet while cut.

    link = ImpairedLink(("cha_tx", "cha_rx"), ("10.203.0.1", "10.203.0.2"), delay_s=0.05, loss=0.01)
    link.start(); link.set(cut=True); ...; link.close()
"""
from __future__ import annotations

import ctypes
import fcntl
import heapq
import os
import random
import selectors
import struct
import subprocess
import threading
import time

TUNSETIFF = 0x400454CA
IFF_TUN, IFF_NO_PI = 0x0001, 0x1000
CLONE_NEWNET = 0x40000000
MAX_PACKET = 65536


def _open_tun_in(namespace: str, name: str) -> int:
    """A TUN device `name` created inside network namespace `namespace`; returns its fd."""
    result: dict = {}

    def create() -> None:  # setns changes only the calling thread's namespace
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            with open(f"/var/run/netns/{namespace}") as handle:
                if libc.setns(handle.fileno(), CLONE_NEWNET) != 0:
                    raise OSError(ctypes.get_errno(), f"setns into {namespace}")
            fd = os.open("/dev/net/tun", os.O_RDWR)
            fcntl.ioctl(fd, TUNSETIFF, struct.pack("16sH22x", name.encode(), IFF_TUN | IFF_NO_PI))
            result["fd"] = fd
        except OSError as error:
            result["error"] = error

    thread = threading.Thread(target=create)
    thread.start()
    thread.join()
    if "error" in result:
        raise result["error"]
    return result["fd"]


class ImpairedLink:
    """Two namespaces (created here, deleted by close()) joined by a forwarded TUN link.

    Args:
        namespaces: (a, b) names of the namespaces to create.
        addresses: (a, b) IPv4 addresses of the two ends (private; they exist only inside the namespaces).
        delay_s: one-way delay; loss: fraction of packets dropped per direction; seed: of the loss.
    """

    def __init__(self, namespaces: tuple[str, str], addresses: tuple[str, str], delay_s: float = 0.05,
                 loss: float = 0.0, seed: int = 0, device: str = "chalink"):
        self.namespaces, self.addresses = namespaces, addresses
        self._lock = threading.Lock()
        self._random = random.Random(seed)
        self.delay_s, self.loss, self.cut = 0.0, 0.0, False
        self.set(delay_s, loss, False)
        self.forwarded = self.dropped = 0
        self._fds: list[int] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        created = []
        try:
            for namespace in namespaces:
                subprocess.run(["ip", "netns", "add", namespace], check=True)
                created.append(namespace)
            for index, (namespace, address) in enumerate(zip(namespaces, addresses)):
                name = f"{device}{index}"
                self._fds.append(_open_tun_in(namespace, name))
                peer = addresses[1 - index]
                for command in (["addr", "add", f"{address}/32", "peer", f"{peer}/32", "dev", name],
                                ["link", "set", name, "up"], ["link", "set", "lo", "up"]):
                    subprocess.run(["ip", "-n", namespace, *command], check=True)
        except (OSError, subprocess.CalledProcessError):
            self._namespaces_created = created
            self.close()
            raise
        self._namespaces_created = created

    def set(self, delay_s: float | None = None, loss: float | None = None, cut: bool | None = None) -> None:
        """Change the impairment (thread-safe); None keeps a setting."""
        with self._lock:
            if delay_s is not None:
                if not delay_s >= 0.0:
                    raise ValueError(f"delay_s must be >= 0, got {delay_s}")
                self.delay_s = float(delay_s)
            if loss is not None:
                if not 0.0 <= loss <= 1.0:
                    raise ValueError(f"loss must lie in [0, 1], got {loss}")
                self.loss = float(loss)
            if cut is not None:
                self.cut = bool(cut)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._forward, name="impaired-link", daemon=True)
        self._thread.start()

    def _forward(self) -> None:
        selector = selectors.DefaultSelector()
        for index, fd in enumerate(self._fds):
            selector.register(fd, selectors.EVENT_READ, self._fds[1 - index])
        due: list[tuple[float, int, int, bytes]] = []
        counter = 0
        while not self._stop.is_set():
            now = time.monotonic()
            while due and due[0][0] <= now:
                _, _, target, packet = heapq.heappop(due)
                try:
                    os.write(target, packet)
                    self.forwarded += 1
                except OSError:
                    self.dropped += 1
            timeout = 0.05 if not due else max(0.0, min(0.05, due[0][0] - now))
            for key, _ in selector.select(timeout):
                packet = os.read(key.fd, MAX_PACKET)
                with self._lock:
                    lost = self.cut or self._random.random() < self.loss
                    delay = self.delay_s
                if lost:
                    self.dropped += 1
                    continue
                counter += 1
                heapq.heappush(due, (time.monotonic() + delay, counter, key.data, packet))
        selector.close()

    def close(self) -> None:
        """Stop forwarding, close the devices and delete the namespaces."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for fd in self._fds:
            os.close(fd)
        self._fds = []
        for namespace in getattr(self, "_namespaces_created", []):
            subprocess.run(["ip", "netns", "del", namespace], check=False)
        self._namespaces_created = []
