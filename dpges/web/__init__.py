"""The browser viewer: WebGL2 DP-GES with no sorting (``dpges serve``, ``dpges export-web``).

``static/`` holds the viewer (HTML + ES modules, no build step); it draws with the same GLSL
files as the desktop renderer (``dpges/render/shaders``), assembled as ``programs.json`` says.
``site.py`` is the one description of the files a viewer site has, used by both commands.
"""
