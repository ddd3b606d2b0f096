"""The SITL's MAVLink endpoint: its links, receiving, and the guarded dispatch of each message.

:func:`open_links` opens the links (like PX4's MAVLink instances, one per URL);
:class:`Endpoint` reads every pending packet of each and hands each message to the
part of the vehicle that serves it: the mission microservice, the parameter microservice,
the command handler, or the offboard setpoint intake. Every message is handled
inside a guard: an undecodable packet, a bad frame, or a handler failing on
whatever a message holds is one refused input (counted, logged), never a crash.
"""

from __future__ import annotations

import time
import traceback
from typing import Any

from terrainflight.link.mission_protocol import MissionServer
from terrainflight.link.params import ParamServer
from terrainflight.link.px4 import AUTOPILOT_COMPONENT, connect, for_autopilot
from terrainflight.link.sitl_commands import CommandHandler
from terrainflight.link.sitl_context import SitlContext
from terrainflight.link.sitl_offboard import OffboardIntake

MAX_PACKETS_PER_POLL = 500
"""Packets read from one link per poll at most (the rest wait for the next step)."""


def open_links(urls: list[str]) -> list[Any]:
    """The vehicle's links, one pymavlink connection per URL, as the autopilot component."""
    return [connect(url, AUTOPILOT_COMPONENT) for url in urls]


class Endpoint:
    """The vehicle's links and what it does with a received message (see the module docstring).

    Parameters
    ----------
    ctx : SitlContext
        The vehicle's shared state (the count of refused inputs, the status line).
    links : list
        The pymavlink connections (:func:`open_links`); closed by :meth:`close`.
    missions, params, commands, setpoints
        The services a message goes to: the mission and parameter microservices, the
        command handler, the offboard setpoint intake.
    """

    def __init__(
        self,
        ctx: SitlContext,
        links: list[Any],
        missions: MissionServer,
        params: ParamServer,
        commands: CommandHandler,
        setpoints: OffboardIntake,
    ) -> None:
        self.ctx = ctx
        self.links = links
        self.missions = missions
        self.param_server = params
        self.commands = commands
        self.setpoints = setpoints

    def poll(self) -> list[Any]:
        """Read and handle every pending message; the (link, message) pairs handled."""
        got: list[Any] = []
        for link in self.links:
            for _ in range(MAX_PACKETS_PER_POLL):
                try:
                    msg = link.recv_msg()
                except Exception as exc:
                    self.ctx.refuse("malformed", f"undecodable packet ({type(exc).__name__}: {exc})")
                    continue
                if msg is None:
                    break
                got.append((link, msg))
        for link, msg in got:
            self._handle_guarded(link, msg)
        self.missions.tick(time.monotonic())
        return got

    def _handle_guarded(self, link: Any, msg: Any) -> None:
        """Handle one message; whatever it holds, a failure is one refused input, never a crash."""
        try:
            self._handle(link, msg)
        except Exception as exc:
            self.ctx.refuse("handler", f"{msg.get_type()}: {type(exc).__name__}: {exc}")
            if self.ctx.refused["handler"] <= 1:
                self.ctx.say(traceback.format_exc().rstrip())

    def _handle(self, link: Any, msg: Any) -> None:
        ctx = self.ctx
        kind = msg.get_type()
        if kind == "BAD_DATA":
            ctx.refuse("malformed", "bad frame")
            return
        if self.missions.handle(link, msg, time.monotonic()) or self.param_server.handle(link, msg):
            return
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            self.commands.handle(link, msg)
        elif kind == "SET_ATTITUDE_TARGET":
            if for_autopilot(msg):
                self.setpoints.attitude(msg)
        elif kind in ("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT"):
            if for_autopilot(msg):
                self.setpoints.position(msg, global_frame=kind == "SET_POSITION_TARGET_GLOBAL_INT")

    def close(self) -> None:
        """Close the links."""
        for link in self.links:
            link.close()
