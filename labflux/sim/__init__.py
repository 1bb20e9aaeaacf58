"""The simulated rig: a virtual clock, a SimWorld, and devices that are views on it."""
