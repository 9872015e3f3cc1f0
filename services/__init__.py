"""The services of a rig: each runs one node (or the recorder) in its own process.

    camera      camera driver + centroiding -> boresight error, frames
    servo       gyro and motor drivers over CAN, velocity loop C_v, safety (timeout ramp, limits, e-stop)
    target      waveform generation -> target mirror over CAN, commanded trajectory
    controller  the DCCC family at its configured rate
    recorder    every message of the rig -> one MCAP per trial
    bench       the virtual hardware: bench physics behind CAN, synthetic camera stream

``run_service(name, ...)`` builds the service from the rig's TrialConfig and runs it under a
:class:`rig.host.ServiceHost` until SIGTERM/SIGINT (or ``duration_s``).
"""

from __future__ import annotations

SERVICES = ("bench", "servo", "target", "camera", "controller", "recorder")
