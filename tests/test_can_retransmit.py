"""Exact lockstep over CAN never waits for good on a lost frame: the bench sends an unanswered
gyro frame again, the servo answers a repeat of the sample it answered with the same motor frame
(no second step), and neither side counts a retransmission as a bad frame."""

import itertools

from drivers.can.links import CanInput, CanOutput, CanPort, LatestCanOutput
from rig.hosts.clock import AnswerGate

_names = itertools.count()


def test_an_unanswered_sample_is_due_again_every_resend_period_until_answered():
    gate = AnswerGate("servo", resend_ns=50)
    gate.sent(0, counter=7)
    assert [gate.resend_due(t) for t in (10, 49, 50, 60, 99, 100)] == [False, False, True, False, False, True]
    gate.answered(7)
    assert not gate.resend_due(1000) and gate.resends == 2
    assert not gate.expects(7) and gate.duplicates == 1        # a second answer to 7 is a duplicate
    assert not gate.expects(9) and gate.duplicates == 1        # another counter is refused, not a duplicate


def test_a_repeated_gyro_frame_is_answered_again_with_the_same_motor_frame_and_not_stepped_twice():
    ch = f"retransmit-{next(_names)}"
    bench_port, servo_port = CanPort("virtual", ch), CanPort("virtual", ch)
    try:
        gate = AnswerGate("servo", resend_ns=0)
        gyro_out = LatestCanOutput(bench_port, "GyroRate", ("rate_x", "rate_y"), extra={"status": 0},
                                   on_sent=gate.sent, period_ns=1_000_000, resend_due=gate.resend_due)
        drive_in = CanInput(bench_port, "MotorCommand", ("drive_x", "drive_y"), on_receive=gate.answered,
                            accept=gate.expects, repeats=True)
        drive_out = CanOutput(servo_port, "MotorCommand", ("drive_x", "drive_y"), extra={"enable": 1},
                              counter=lambda: gyro_in.last_counter or 0)
        gyro_in = CanInput(servo_port, "GyroRate", ("rate_x", "rate_y"), on_repeat=drive_out.resend)

        gyro_out.send(5_000_000, (0.25, -0.5))
        gyro_out.after_steps(5_000_000)                 # sample 5 goes out
        samples = gyro_in.poll(0)
        assert [s.counter for s in samples] == [5]
        drive_out.send(0, (1.0, 2.0))                   # the servo steps once and answers 5 ...
        gyro_out.poll(0)                                # ... the bench, not seeing it yet, sends 5 again
        assert gyro_in.poll(0) == [] and gyro_in.repeated == 1      # not a new sample
        assert drive_out.resent == 1                    # the same answer again
        got = drive_in.poll(0)                          # the bench takes the first, the repeat is counted
        assert [(*s, s.counter) for s in got] == [(1.0, 2.0, 5)] and drive_in.repeated == 1
        assert not gate.resend_due(10**12)              # answered: nothing more to send
        assert servo_port.codec.rejected.get("repeated_counter", 0) == 0
        assert bench_port.codec.rejected.get("repeated_counter", 0) == 0
    finally:
        bench_port.close()
        servo_port.close()


def test_a_repeat_of_a_sample_not_answered_yet_gets_no_stale_answer():
    ch = f"retransmit-{next(_names)}"
    bench_port, servo_port = CanPort("virtual", ch), CanPort("virtual", ch)
    try:
        drive_out = CanOutput(servo_port, "MotorCommand", ("drive_x", "drive_y"), extra={"enable": 1},
                              counter=lambda: gyro_in.last_counter or 0)
        gyro_in = CanInput(servo_port, "GyroRate", ("rate_x", "rate_y"), on_repeat=drive_out.resend)
        gyro_out = LatestCanOutput(bench_port, "GyroRate", ("rate_x", "rate_y"), extra={"status": 0},
                                   period_ns=1_000_000)
        for t in (4_000_000, 5_000_000):
            gyro_out.send(t, (0.0, 0.0))
            gyro_out.after_steps(t)
        assert [s.counter for s in gyro_in.poll(0)] == [4, 5]
        drive_out.send(0, (1.0, 1.0))          # answers 5 (the newest)
        gyro_out.resend()                      # 5 again: answered, so the same frame goes back
        gyro_in.poll(0)
        assert drive_out.resent == 1
        assert not drive_out.resend(4)         # a repeat naming another sample gets nothing
    finally:
        bench_port.close()
        servo_port.close()
