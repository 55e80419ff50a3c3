"""The on-robot daemon: devices, lockstep sampler, recorder, drive arbiter."""
