"""Robot descriptions (URDF + drive tables) shared by the emulator, the controller and the analysis."""
