"""SITL downward-camera renderer for Homeward (numpy + OpenCV).

Public API (see sitl/README-camera.md for conventions and the stream protocol)::

    from sitl.camera import World, WorldConfig, Region, CameraModel, Renderer, SensorModel, SensorConfig, Pose

    world = World(WorldConfig(seed=1))
    cam = CameraModel(640, 480, hfov_deg=90.0)
    r = Renderer(world, cam, SensorModel(SensorConfig(seed=1), 640, 480))
    frame = r.render(Pose(t_s=12.0, x_e_m=0, y_n_m=0, z_u_m=50, roll_rad=0, pitch_rad=0, yaw_rad=0))
    world.region_at(10.0, -3.0)      # -> Region.GRASS / ROAD / ...
"""

from .geometry import CameraModel, ground_to_pixel, mount_rotation, pixel_to_ground
from .pose import Pose, PoseBuffer, Trajectory, generate_leg
from .regions import Region
from .render import Frame, Renderer, RenderOptions
from .sensor import SensorConfig, SensorModel
from .world import World, WorldConfig

__all__ = ["World", "WorldConfig", "Region", "CameraModel", "Renderer", "RenderOptions", "Frame", "SensorModel",
           "SensorConfig", "Pose", "PoseBuffer", "Trajectory", "generate_leg", "ground_to_pixel", "pixel_to_ground",
           "mount_rotation"]
