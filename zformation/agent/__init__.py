"""One robot's decisions on a Config: its control step (robot.py), its planned p_r (planner.py)."""
