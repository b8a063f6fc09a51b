"""The virtual Kinect: physically based synthetic scanning sessions with ground truth."""
