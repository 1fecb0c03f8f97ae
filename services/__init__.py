"""The model services: phase, period, trajectory. Each folder holds its model, training and process;
services depend on `shared/` only, never on each other."""
