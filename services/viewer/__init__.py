"""The live viewer: bus or MCAP recording -> rerun (robot, cameras, touch, plots)."""
