"""Tianji Marvin bimanual robot: kinematics (real pymarvin SDK) and the LeRobot adapter."""
