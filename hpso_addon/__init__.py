"""HPSO Mocap add-on: import point-cloud sequences, add the 24-dof rig, fit and key.

In Blender: File > Import > Point Cloud Sequence (one object whose points follow the
timeline) or > Depth Sequence (a depth camera's take, in its floor-standing world, with a
camera at the sensor; Add Capture Volume bounds the person search), then in the 3D viewport's sidebar tab "Mocap": Add HPSO Armature, Calibrate
Subject, Fit Sequence (the engine runs as a separate process; keys stream in; Esc or Cancel
keeps what is keyed), Fit Current Frame, Resume Fit, exports.

Layers: ``core/`` needs no bpy (engine commands, process client, cloud reading, rig data;
tested in plain Python); ``blender/`` holds the bpy workers, callable from scripts
(``blender --background --python ...``) without any UI: ``cloud.load``,
``armature.build_armature``, ``fit.run_fit``, ``keying.key_record``, ``export``,
``retarget``; ``headless.py`` the batch pipeline on them (``blender --command hpso_fit``);
``ui/`` holds the thin operators (``*_ops.py``), the panel, the scene
settings and the preferences, which hand their settings to those workers.

This file imports nothing from Blender at module level, so ``core/`` imports in plain
Python; the Blender classes are imported and registered in ``register()``.
"""

from __future__ import annotations

classes: tuple = ()  # the registered classes, in registration order (set by register)
_cli = None  # the handle of ``blender --command hpso_fit`` (headless.command)


def _classes() -> tuple:
    from .ui import (
        armature_ops,
        calibrate_ops,
        cloud_ops,
        export_ops,
        fit_ops,
        panel,
        preferences,
        properties,
        volume_ops,
    )

    return (
        preferences.HPSO_AddonPreferences,
        properties.HPSO_PG_settings,
        cloud_ops.HPSO_OT_import_cloud,
        cloud_ops.HPSO_OT_import_depth,
        volume_ops.HPSO_OT_add_volume,
        armature_ops.HPSO_OT_add_armature,
        calibrate_ops.HPSO_OT_calibrate_subject,
        fit_ops.HPSO_OT_fit_sequence,
        fit_ops.HPSO_OT_fit_current_frame,
        fit_ops.HPSO_OT_cancel_fit,
        fit_ops.HPSO_OT_resume_fit,
        fit_ops.HPSO_OT_key_jsonl,
        fit_ops.HPSO_OT_check_engine,
        *export_ops.CLASSES,
        panel.HPSO_PT_main,
        panel.HPSO_PT_subject,
        panel.HPSO_PT_fit,
        panel.HPSO_PT_export,
    )


def register() -> None:
    import bpy

    from .blender import cloud
    from .ui import armature_ops, cloud_ops, properties

    global classes
    classes = _classes()
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.hpso = bpy.props.PointerProperty(type=properties.HPSO_PG_settings)
    bpy.types.TOPBAR_MT_file_import.append(cloud_ops.menu_import)
    bpy.types.TOPBAR_MT_file_import.append(cloud_ops.menu_import_depth)
    bpy.types.VIEW3D_MT_armature_add.append(armature_ops.menu_add)
    cloud.register_handlers()
    global _cli
    from . import headless

    _cli = bpy.utils.register_cli_command(headless.COMMAND, headless.command)


def unregister() -> None:
    import bpy

    from .blender import calibrate, cloud
    from .ui import armature_ops, cloud_ops, fit_ops

    session = fit_ops.ACTIVE["session"]
    if session is not None:
        session.cancel()  # never leave an engine running behind a disabled add-on
    calibrate.stop_active()
    cloud.unregister_handlers()
    global _cli
    if _cli is not None:
        bpy.utils.unregister_cli_command(_cli)
        _cli = None
    bpy.types.VIEW3D_MT_armature_add.remove(armature_ops.menu_add)
    bpy.types.TOPBAR_MT_file_import.remove(cloud_ops.menu_import_depth)
    bpy.types.TOPBAR_MT_file_import.remove(cloud_ops.menu_import)
    del bpy.types.Scene.hpso
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
