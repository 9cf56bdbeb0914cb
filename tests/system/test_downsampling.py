"""Rates per consumer on loopback: a cloud router receives joints at 10 Hz, the site at 200.

    publisher (client of the site router): arm/arm1/joints, arm/arm2/joints at 200 Hz
        -> site router (config/zenoh/router.json5)  -> near subscriber (client): 200 Hz
              | router-to-router link
              v
           cloud router (config/zenoh/cloud-router.json5, downsampling ingress 10 Hz
           per arm) -> far subscriber (client): about 10 Hz per arm

Both routers are ``armada router`` processes on the shipped configs with ``--listen`` and
``--connect`` on 127.0.0.1 in place of the documentation addresses. The far side must get
each arm at about 10 Hz (the rate is per rule, one rule per arm), the near side every
sample; the other keys (here ``arm/arm1/status``) cross unthinned.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from contextlib import ExitStack
from pathlib import Path

import zenoh

from testbed.gateway import free_tcp_port
from testbed.waiting import wait_until as wait_for
from tests.system.test_scale_out import open_client, router

ARMS = ("arm1", "arm2")
PUSH_HZ = 200
WINDOW_S = 3.0


class Counts:
    """Samples per key, from Zenoh's threads."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.by_key: Counter[str] = Counter()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.by_key[str(sample.key_expr)] += 1

    def take(self) -> Counter[str]:
        with self._lock:
            found, self.by_key = self.by_key, Counter()
        return found


def test_the_cloud_router_gets_joints_at_10_hz_per_arm_while_the_site_keeps_200(
    tmp_path: Path,
) -> None:
    site_port, cloud_port = free_tcp_port(), free_tcp_port()
    near, far = Counts(), Counts()
    with ExitStack() as stack:
        stack.enter_context(router("router.json5", site_port, cloud_port, tmp_path))
        stack.enter_context(router("cloud-router.json5", cloud_port, site_port, tmp_path))
        publisher_session = stack.enter_context(open_client(site_port))
        near_session = stack.enter_context(open_client(site_port))
        far_session = stack.enter_context(open_client(cloud_port))
        stack.callback(near_session.declare_subscriber("arm/**", near).undeclare)
        stack.callback(far_session.declare_subscriber("arm/**", far).undeclare)
        publishers = {
            arm: publisher_session.declare_publisher(
                f"arm/{arm}/joints", congestion_control=zenoh.CongestionControl.DROP
            )
            for arm in ARMS
        }
        status = publisher_session.declare_publisher("arm/arm1/status")
        done = threading.Event()
        put = Counter[str]()

        def push() -> None:  # 200 Hz per arm, a status every 50 ms, until told to stop
            tick, start = 0, time.monotonic()
            while not done.is_set():
                for arm, publisher in publishers.items():
                    publisher.put(b'{"arm":"%s"}' % arm.encode())
                    put[arm] += 1
                if tick % 10 == 0:
                    status.put(b'{"status":"idle"}')
                    put["status"] += 1
                tick += 1
                time.sleep(max(0.0, start + tick / PUSH_HZ - time.monotonic()))

        pusher = threading.Thread(target=push, daemon=True)
        pusher.start()
        stack.callback(pusher.join, 10)
        stack.callback(done.set)
        wait_for(
            lambda: all(far.by_key[f"arm/{arm}/joints"] for arm in ARMS),
            30,
            "every arm's joints at the cloud router's client",
        )
        near.take(), far.take()
        sent_before = dict(put)
        time.sleep(WINDOW_S)
        got_near, got_far = near.take(), far.take()
        sent = {key: put[key] - sent_before.get(key, 0) for key in put}

    for arm in ARMS:
        key = f"arm/{arm}/joints"
        far_hz = got_far[key] / WINDOW_S
        assert 7 <= far_hz <= 13, (key, far_hz, got_far)  # 10 Hz: per arm, not shared
        # the site's clients keep every sample put meanwhile (a window edge aside)
        assert got_near[key] >= 0.9 * sent[arm], (key, got_near[key], sent[arm])
        assert sent[arm] / WINDOW_S > 50, sent  # the publisher kept well above 10 Hz
    # a key without a rule crosses as it comes
    assert got_far["arm/arm1/status"] >= 0.9 * sent["status"], (got_far, sent)
