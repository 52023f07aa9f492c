"""ss3dctl: sparsely-supervised 3D detection dataset curation (SS3D++)."""

__version__ = "0.1.0"
