"""Simulated piezo stepper: physics plant and the simulated board on a CAN bus."""
