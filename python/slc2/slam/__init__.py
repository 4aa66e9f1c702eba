"""The SLAM system: configuration, tracking, mapping (global BA over a keyframe ray store), the run loop."""
