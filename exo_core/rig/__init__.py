"""The rig: the robot interface, the controller, the safety supervisor, the simulated
robot and its wearer, the compiled tick that joins them over one state layout, the batch
of many rigs, and what the hardware can render. The controller and the supervisor import
nothing of the simulator (docs/architecture.md, "One state, stages written once")."""
