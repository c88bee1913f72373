"""tagdock onboard: the agent that runs on the vehicle (camera, Zenoh, MAVLink)."""
