"""The nodes (worldsim, leader, agent), their loop, and the programs' shared plumbing."""
