"""kittishape: dense, temporally consistent car shapes from sparse, badly aligned lidar tracks."""

__version__ = "0.1.0"
