"""Deployment as on a robot, on the wall clock (`fdl deploy realtime`, docs/realtime.md).

Modules: run (one run: the processes, the loop, the outputs), control (the control loop), clock
(absolute-deadline ticks), watchdog, teacher_server (the teacher's process and its client), robot
(the protocol the runtime needs of a robot), simulated (the simulator behind it, in real time), wire
(the messages between the processes), processes (child processes that are always ended). Nothing
else in fdl imports this package but the command line.
"""
