"""dpges.render — the real-time OpenGL/WebGL2 renderer (layer 5; later issue)."""
