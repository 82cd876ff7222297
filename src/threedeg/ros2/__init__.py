"""``threedeg ros2``: a resident ROS 2 node over Eclipse Cyclone DDS, without a ROS install (docs/design.md,
"ROS 2 node").

``messages`` (the wire types; needs the ``ros2`` extra), ``pointcloud2`` (PointCloud2 ↔ points, numpy only),
``covariance`` (the pose covariance of an answer, numpy only), ``node`` (the node and its command).
Importing this package imports nothing of the extra.
"""
