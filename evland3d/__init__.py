"""evland3d: evidence-based landing-site selection and visual-servo landing on Open3D."""

__version__ = "0.1.0"
