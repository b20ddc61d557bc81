"""Episodes and transitions: collection, assembly from step records, buffers."""
