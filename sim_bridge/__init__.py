"""Physics and world of counterdrone: JSBSim airframes, frames, lockstep clock."""
