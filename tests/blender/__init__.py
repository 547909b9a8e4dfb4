"""Blender-side test code: the drivers run as scripts in a ``bpy`` subprocess
(``blender_driver``, ``blender_faults_driver``) and the code-built test rigs
(``blender_rigs``).  Not collected by pytest."""
