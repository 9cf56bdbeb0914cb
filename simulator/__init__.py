"""A simulator of RealMan arm controllers, for tests and demos without an arm.

Each simulated controller answers ``\\r\\n``-framed JSON commands on TCP (those the
official SDK sends on connect, ``set_realtime_push`` / ``get_realtime_push``) and,
once a push target is set, sends realtime datagrams over UDP every ``cycle`` x 5 ms.
Faults can be injected from Python, a control channel or a scenario file.

Python API::

    from simulator import ArmSpec, SimulatorThread   # Simulator for asyncio code

    spec = ArmSpec(dof=7, model="RM75-6F", firmware="current", force="six_axis",
                   motion=True, sections=frozenset({"lift", "hand", "aloha", "plus"}))
    with SimulatorThread([spec, spec], host="127.0.0.1", base_port=0) as sim:
        arm = sim.arms[0]
        arm.tcp_port            # bound TCP port (base_port 0: each arm its own ephemeral port)
        arm.push_target         # (ip, port) or None
        arm.datagrams_sent      # int
        arm.last_datagram       # bytes of the last datagram sent, or None
        arm.commands_received   # list[str] of command names, in order
        sim.inject(0, "arm_err", code=0x100D)    # thread-safe; raises FaultError if bad
        sim.inject(0, "reboot", down_s=1.0)
        sim.inject(0, "takeover", ip="127.0.0.1", port=40000)
        sim.inject("all", "clear")

    async with Simulator([spec]) as sim: ...      # same, on the running loop

Fault kinds and parameters (``simulator.faults``): arm_err(code), sys_err(code),
err(codes), joint_err(joint 1-based, bits), temp_ramp(joint, to_c, over_s), estop,
stop_push, resume_push, reboot(down_s; also forgets the push config and clears faults),
drop(percent), corrupt(percent, mode truncate|garbage|mixed), takeover(ip, port), clear.

Modules, bottom up: ``spec`` (what an arm is) -> ``faults`` (fault requests and state)
-> ``signals`` (motion model -> raw datagram) -> ``commands`` (SDK connect replies)
-> ``controller`` (one arm: TCP server, push config) -> ``pusher`` (one tick loop)
-> ``control`` (control channel) -> ``app`` (composition) -> ``cli``.
"""

from simulator.app import Simulator, SimulatorThread
from simulator.controller import ArmController
from simulator.errors import FaultError, ScenarioError, SimulatorError, SpecError
from simulator.spec import ArmSpec

__all__ = [
    "ArmController",
    "ArmSpec",
    "FaultError",
    "ScenarioError",
    "Simulator",
    "SimulatorError",
    "SimulatorThread",
    "SpecError",
]
