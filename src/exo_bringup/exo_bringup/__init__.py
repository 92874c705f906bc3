"""System start-up (the exo command and launch files), MCAP recording and replay, analysis, experiments and the operator console."""
