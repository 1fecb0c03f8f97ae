"""The joint-PCB simulator: six emulated PCBs on any python-can bus (`exo sim pcb`).

`replay` mode plays real gait cycles (motion.py), `track` mode follows received setpoints through
first-order actuator dynamics; faults.py injects the failures the bridge must survive.
"""
