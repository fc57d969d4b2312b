"""mems_ilc_ros: vision-based iterative learning control of MEMS micropositioning stages."""

__version__ = "0.1.0"
