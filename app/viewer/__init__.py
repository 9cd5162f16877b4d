"""The browser app's parts: geometry of the 3D view, overlays, playback, scene, export."""
