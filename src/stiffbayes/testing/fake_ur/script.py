"""What ur_rtde's control script (``def rtde_control(): ...``) does on a controller.

Its ``rtde_cmd()`` / ``process_cmd()`` main loop, cycle by cycle: input_int_register_0
carries the command id, the arguments sit in the input int/double registers,
output_int_register_0 = 1 signals *ready*, 2 *done with command*,
output_int_register_1 is the ``isSteady`` answer, output_int_register_2 the
async-progress word (op id, change count, running). Commands emulated: moveJ (1,
sync and async), zeroFtSensor (8), setPayload (17), triggerProtectiveStop (31),
stopL/stopJ (33/34), isSteady (47), stopScript (255); any other command is logged as
unsupported and answered *done*.
"""

from __future__ import annotations

import numpy as np

from stiffbayes.testing.fake_ur.plants import Decel, MoveJ

__all__ = ["ControlScript", "CMD_NAMES"]

# command ids of ur_rtde's control script (RTDE::RobotCommand::Type)
CMD_NAMES = {
    0: "noCmd", 1: "moveJ", 2: "moveJ_IK", 3: "moveL", 4: "moveL_FK", 6: "forceMode", 7: "forceModeStop",
    8: "zeroFtSensor", 9: "speedJ", 10: "speedL", 11: "servoJ", 12: "servoC", 15: "speedStop", 16: "servoStop",
    17: "setPayload", 18: "teachMode", 19: "endTeachMode", 29: "setTcp", 31: "triggerProtectiveStop",
    33: "stopL", 34: "stopJ", 35: "setWatchdog", 47: "isSteady", 65: "setTargetPayload", 255: "stopScript",
}
REALTIME_CMDS = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71}
RDY_FOR_CMD, DONE_WITH_CMD = 1, 2


class ControlScript:
    """What ur_rtde's control script does on a controller, cycle by cycle."""

    def __init__(self, ctrl, name: str, reg_offset: int):
        self.c, self.name, self.off = ctrl, name, reg_offset
        self.executing = False
        self.pending = None  # a synchronous command waiting for its motion to end (and the plant)
        self.keep_running = True
        self.hung = False
        self.async_wr = 0
        self.async_op = 0
        self.async_active = False
        self.write_async(-1)  # reset_async_progress()
        self.c.out_int[self.off] = RDY_FOR_CMD  # signal_ready()

    # output_int_register_2: | op id (24-30) | change count (16-23) | running (15) | progress |
    def write_async(self, value: int):
        self.async_wr += 1
        if self.async_wr > 127:
            self.async_wr = 0
        if value == 0:
            self.async_op += 1
            if self.async_op > 127:
                self.async_op = 0
        reg = self.async_wr * 65536 + self.async_op * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self.c.out_int[self.off + 2] = reg
        self.async_active = value >= 0

    def async_finished(self):
        if self.async_active:
            self.write_async(-1)

    def stop_async_move(self):
        if self.c.motion is not None and self.c.motion_kind == "async":
            self.c.motion = None
            self.c.motion_kind = None
            self.async_finished()

    def step(self):
        c, off = self.c, self.off
        if self.hung:
            return
        if self.pending is not None:
            if c.motion is None and c.plant_settled():  # movej() returns when the arm is there
                self.pending = None
                c.out_int[off] = DONE_WITH_CMD
                self.executing = True
            return
        cmd = int(c.in_int[off])
        if cmd in REALTIME_CMDS:
            self.process(cmd)
            c.out_int[off] = RDY_FOR_CMD
        elif cmd == 0:
            self.executing = False
            c.out_int[off] = RDY_FOR_CMD
        elif not self.executing:
            self.process(cmd)
            if not self.keep_running:
                c.end_program("stopScript received")
                return
            if self.pending is None:
                c.out_int[off] = DONE_WITH_CMD
            self.executing = True

    def process(self, cmd: int):
        c, off = self.c, self.off
        name = CMD_NAMES.get(cmd, f"cmd{cmd}")
        di = [float(x) for x in c.in_double[off : off + 12]]
        ii = [int(x) for x in c.in_int[off : off + 8]]
        if cmd == 1:
            q, v, a, asyn = di[:6], di[6], di[7], ii[1]
            c.log.write("command", name=name, cmd=cmd, q=q, speed=v, acceleration=a, **{"async": asyn},
                        q_from=c.q.tolist(), controller_time=c.now)
            self.stop_async_move()
            s = c.scale_for(MoveJ(c.q, q, v, a, c.now).T)
            if asyn == 1:
                self.write_async(0)  # move_thread: signal_async_operation_started()
                c.start_motion(MoveJ(c.q, q, v * s, a * s * s, c.now), "async", name)
            else:
                c.start_motion(MoveJ(c.q, q, v * s, a * s * s, c.now), "sync", name)
                if c.motion is not None:
                    self.pending = name
        elif cmd in (33, 34):
            a, asyn = di[0], ii[1]
            c.log.write("command", name=name, cmd=cmd, deceleration=a, **{"async": asyn}, controller_time=c.now)
            moving = c.motion is not None
            self.stop_async_move()
            if moving and float(np.max(np.abs(c.qd))) > 0.0:
                if asyn == 1:
                    self.write_async(0)  # stop_thread: signal_async_operation_started()
                s = c.cfg.time_scale
                c.start_motion(Decel(c.q, c.qd, a * s * s, c.now), "sync" if asyn != 1 else "stop", name)
                if asyn != 1 and c.motion is not None:
                    self.pending = name
            else:
                c.qd[:] = 0.0
        elif cmd == 8:
            c.log.write("command", name=name, cmd=cmd, controller_time=c.now)
            c.zero_ft()
        elif cmd == 17:
            mass, cog = di[0], di[1:4]
            c.log.write("command", name=name, cmd=cmd, mass=mass, cog=cog, controller_time=c.now)
            if all(x == 0.0 for x in cog):  # PolyScope 5 script keeps the current cog
                cog = list(c.payload_cog)
            c.payload, c.payload_cog = mass, tuple(cog)
        elif cmd == 47:
            steady = c.is_steady()
            c.out_int[off + 1] = 1 if steady else 0
            c.log.write("command", name=name, cmd=cmd, result=steady, controller_time=c.now)
        elif cmd == 31:
            c.log.write("command", name=name, cmd=cmd, controller_time=c.now)
            c.protective_stop("triggerProtectiveStop() from the client")
        elif cmd == 255:
            c.log.write("command", name=name, cmd=cmd, controller_time=c.now)
            self.keep_running = False
        else:
            c.log.write("command", name=name, cmd=cmd, supported=False, int_registers=ii, double_registers=di,
                        controller_time=c.now)
