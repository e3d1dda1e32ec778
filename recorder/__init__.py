"""Clock, episode state machine, MCAP episode writer, episode store, crash recovery, health.

recorder.format is THE episode-file contract; the server side (trainer/) reads episodes only through it.
"""
