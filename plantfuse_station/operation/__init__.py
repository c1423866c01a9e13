"""The long-running service and how operators reach it: the daemon, its schedule, the control
socket, the processing queue behind the captures, and the signals that stop it safely."""
