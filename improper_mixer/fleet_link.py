"""A fleet group's side of the learner link: the mixer node's topics to and from the learner node.

Thin: messages in and out, everything else is :class:`improper_mixer.fleet.FleetClient` (the
learner as the group's :class:`~improper_mixer.mixer.Mixer` sees it). With ``fleet_learner`` =
``/<ns>/learner`` the group

* subscribes ``/<ns>/learner/theta`` (latched; the learner's theta, iteration, settings, and
  whether it has finished; also its heartbeat, once a second) and ``/<ns>/learner/plans`` (every
  group's plans: this one takes those addressed to its mixer's full name);
* publishes ``/<ns>/learner/group_status`` (once a second, and when it needs work) and
  ``/<ns>/learner/results`` (each finished episode).

All are std_msgs/String holding JSON (:mod:`improper_mixer.fleet`).
"""
from __future__ import annotations

import time

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from std_msgs.msg import String

from .fleet import STATUS_PERIOD_S, FleetClient, read_plan, read_theta
from .mixer import Phase
from .ros_util import HISTORY_QOS, LATCHED_QOS, STREAM_QOS

__all__ = ['FleetLink']


class FleetLink:
    """Publishers, subscriptions and the status timer of a fleet group's mixer node."""

    def __init__(self, node, cfg):
        self.node = node
        self.cfg = cfg
        base = cfg.fleet_learner
        self.group = node.get_fully_qualified_name()
        self.pub_status = node.create_publisher(String, f'{base}/group_status', STREAM_QOS)
        self.pub_result = node.create_publisher(String, f'{base}/results', HISTORY_QOS)   # a late recorder too
        theta0 = np.broadcast_to(np.asarray(cfg.learner.theta0, dtype=np.float64), (len(cfg.controllers),))
        self.client = FleetClient(
            self.group, len(cfg.controllers), lambda text: self.pub_status.publish(String(data=text)),
            lambda text: self.pub_result.publish(String(data=text)), time.monotonic_ns, cfg.learner_timeout,
            theta0=theta0)
        self.mine = {'controllers': list(cfg.controllers), 'episode_length': cfg.episode_length,
                     'gamma': cfg.learner.gamma, 'seed': cfg.learner.seed, 'dwell_ticks': cfg.dwell_ticks}
        self.mixer = None
        self._left = False

    def connect(self, mixer) -> None:
        node = self.node
        self.mixer = mixer
        base = self.cfg.fleet_learner
        node.create_subscription(String, f'{base}/theta', self._on_theta, LATCHED_QOS)
        node.create_subscription(String, f'{base}/plans', self._on_plan, STREAM_QOS)
        node.create_timer(STATUS_PERIOD_S, self._on_status_timer, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _on_theta(self, msg) -> None:
        try:
            d = read_theta(msg.data)
        except ValueError as exc:
            self.node.log('warn', f'ignoring a malformed message on {self.cfg.fleet_learner}/theta: {exc}', 5.0)
            return
        record = self.client.on_theta(d)
        problem = self.client.check_settings(self.mine)
        if problem:
            self.mixer.fail(f'this group cannot play the learner {self.cfg.fleet_learner}\'s episodes: {problem}', code=2)
            return
        if not self.mixer.done:
            self.mixer.on_remote_update(record)

    def _on_plan(self, msg) -> None:
        try:
            plan = read_plan(msg.data, len(self.cfg.controllers))
        except ValueError as exc:
            self.node.log('warn', f'ignoring a malformed plan on {self.cfg.fleet_learner}/plans: {exc}', 5.0)
            return
        if self.client.on_plan(plan) and not self.mixer.done:
            self.mixer.on_plan()

    def leave(self, timeout_s: float = 0.5) -> None:
        """Say this group stops (its plan, if any, goes to another group at once), and give the
        message a moment to be delivered before the node goes."""
        if self._left:
            return
        self._left = True
        self.pub_status.publish(String(data=self.client.status(leaving=True)))
        try:
            self.pub_status.wait_for_all_acked(Duration(seconds=timeout_s))
        except Exception:  # noqa: BLE001 - a context already shut down: nothing more to deliver
            pass

    def _on_status_timer(self) -> None:
        # nothing before the mixer has started (a group still waiting for its own graph must not
        # be given work it cannot play) or after it has ended
        phase = self.mixer.phase
        if phase is Phase.WAITING or self.mixer.done or self._left:
            return
        paused = phase in (Phase.LOCKED, Phase.STALLED, Phase.PAUSED)
        self.pub_status.publish(String(data=self.client.status(paused)))
