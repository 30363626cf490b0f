"""Writers for stream results in the formats 3D tools read.

Every sink here is pure numpy (plus Pillow for PNG); the Rerun, rosbag and Foxglove sinks
import their optional packages only when they are constructed.
Conventions shared by all sinks (the rosbag and Foxglove sinks re-express the world in ROS's
REP 103 axes, see `robotics`):

- world frame = the first camera's frame, OpenCV axes (x right, y down, z forward);
- ``extrinsic`` [3, 4] is camera-from-world, ``intrinsic`` [3, 3] is in pixels of the
  model input (the image size the server resized frames to);
- depth is along the camera z axis, in the model's units (metres for a metric model).
"""

from xstreamvggt_client.sinks.camera import camera_to_world, rotation_to_quaternion
from xstreamvggt_client.sinks.colmap import write_colmap_text
from xstreamvggt_client.sinks.depth import write_depth_maps
from xstreamvggt_client.sinks.glb import read_glb_points, write_glb_points
from xstreamvggt_client.sinks.ply import read_ply_points, write_ply_points
from xstreamvggt_client.sinks.pointcloud import PointSet, select_points, voxel_downsample
from xstreamvggt_client.sinks.trajectory import write_tum_trajectory

__all__ = [
    "PointSet",
    "camera_to_world",
    "read_glb_points",
    "read_ply_points",
    "rotation_to_quaternion",
    "select_points",
    "voxel_downsample",
    "write_colmap_text",
    "write_depth_maps",
    "write_glb_points",
    "write_ply_points",
    "write_tum_trajectory",
]
