"""The engine: one block loop, one clock and its pacing, with every autopilot as a backend.

Everything attached to the engine (the log recorder, the Zenoh mirror, the battery, scenario events
and checks) works for every backend: the built-in autopilot in process, or any autopilot over the PX4
simulator API.
"""
