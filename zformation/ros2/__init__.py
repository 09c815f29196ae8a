"""ROS 2 over rmw_zenoh: the wire format (``rmw``), its messages in CDR (``msgs``)."""
