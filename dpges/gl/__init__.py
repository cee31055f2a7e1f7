"""OpenGL context creation shared by everything that draws with moderngl."""
