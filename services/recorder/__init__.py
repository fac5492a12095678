"""recorder: every message to a replayable MCAP log and to Rerun; replay and log inspection."""
