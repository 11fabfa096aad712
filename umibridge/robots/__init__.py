"""Robot adapters (one folder per robot, config beside the class, LeRobot style)."""
