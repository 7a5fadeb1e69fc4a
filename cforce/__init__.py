"""cforce: contact-force estimation for steerable ablation catheters from video."""

__version__ = "0.1.0"
