# SPDX-License-Identifier: Apache-2.0
"""``/pbf/melt_pool/image_raw`` and ``camera_info``: the throttled image stream of a frame source.

The sim plant and the camera node both publish, beside every MeltPoolFrame, every n-th
frame's own ``sensor_msgs/Image`` (the one inside the frame: same stamp, frame_id and bytes)
with an uncalibrated CameraInfo, ``image_rate`` times a second of the frames' own time
(:func:`pbf_core.imaging.decimation`). With ``image_rate`` 0 neither topic exists.
"""

from typing import Any

from pbf_core import imaging
from pbf_interfaces.msg import MeltPoolFrame
from sensor_msgs.msg import CameraInfo, Image

from . import qos
from .conversions import camera_info_msg
from .params import Param

IMAGE_RATE_PARAM = Param(
    'image_rate', 10.0, 'frames a second (of frame time) also published on '
    'pbf/melt_pool/image_raw and camera_info; 0 = no image topics', 0.0, 100000.0,
    read_only=True)
"""The parameter of the plant and the camera node."""


class FrameImages:
    """The image stream of a frame publisher.

    Parameters
    ----------
    node : rclpy.node.Node
        The publishing node.
    image_rate : float
        Images a second of frame time; 0: no publishers.

    Attributes
    ----------
    sent : int
        Images published so far.
    """

    def __init__(self, node: Any, image_rate: float) -> None:
        self.image_rate = image_rate
        self.sent = 0
        self.every = 0
        self.image_pub = self.info_pub = None
        if image_rate > 0:
            self.image_pub = node.create_publisher(Image, 'pbf/melt_pool/image_raw',
                                                   qos.IMAGE_QOS)
            self.info_pub = node.create_publisher(CameraInfo, 'pbf/melt_pool/camera_info',
                                                  qos.IMAGE_QOS)

    def start_layer(self, sample_rate: float) -> None:
        """Set the decimation of a layer whose frames come at ``sample_rate`` [Hz]."""
        self.every = imaging.decimation(sample_rate, self.image_rate) if self.image_pub else 0

    def offer(self, frame: MeltPoolFrame) -> bool:
        """Publish the frame's image and camera_info if its sample is due; True if it was."""
        if not self.every or frame.sample % self.every:
            return False
        self.image_pub.publish(frame.image)
        self.info_pub.publish(camera_info_msg(frame.image))
        self.sent += 1
        return True
