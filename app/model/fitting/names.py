"""Display names, with units, of the body fits' options and metrics (Qt-free).

One table for the fit panel's form, its metrics and parameters tables: the keys stay the
engine's names (what :func:`engine.fitting.run.known_weights` accepts and a fit's
``metrics`` holds); only what is shown changes. A key missing from the table is shown by
:func:`display_name`'s rule (words from the key, its unit suffix as a unit).
"""
from __future__ import annotations

#: key -> what the fit panel shows (units in brackets: mm, %, L, degrees, rad)
DISPLAY_NAMES: dict[str, str] = {
    # options: iterations and learning rates
    "stage1_iterations": "Stage 1 iterations (silhouette)",
    "stage2_iterations": "Stage 2 iterations (boundary)",
    "initial_iterations": "Initial iterations",
    "free_iterations": "Free-form iterations",
    "volume_iterations": "Volume iterations",
    "placement_iterations": "Placement iterations",
    "pose_iterations": "Pose iterations",
    "lr_shape": "Shape learning rate",
    "lr_pose": "Pose learning rate",
    "lr_translation_mm": "Translation learning rate (mm)",
    "lr_offsets_mm": "Vertex offset learning rate (mm)",
    # options: loss weights
    "w_out": "Weight: model outside the mask",
    "w_in": "Weight: mask outside the model",
    "w_landmarks": "Weight: landmarks",
    "w_shape": "Weight: shape prior",
    "w_pose": "Weight: pose prior",
    "w_hand": "Weight: hands",
    "w_height": "Weight: stature",
    "w_model_to_scan": "Weight: model-to-scan distance",
    "w_volume": "Weight: volume",
    "w_laplacian": "Weight: smoothness (Laplacian)",
    "w_tangential": "Weight: tangential offsets",
    "point_weight": "Weight of the scan points",
    # options: geometry and sampling
    "work_spacing_mm": "Working pixel size (mm)",
    "boundary_points": "Boundary points",
    "point_to_line": "Point-to-line boundary distance",
    "contour_refresh": "Contour refresh (iterations)",
    "normal_refresh": "Normal refresh (iterations)",
    "volume_tolerance": "Volume tolerance (fraction)",
    "table_sharpness": "Table sharpness",
    "max_pair_mm": "Largest point pair distance (mm)",
    "max_points": "Most scan points",
    "samples": "Surface samples",
    "metric_samples": "Samples for the metrics",
    "pose_sigma_rad": "Pose prior SD (rad)",
    "distal_sigma_rad": "Distal joints prior SD (rad)",
    "robust_start_mm": "Robust scale at start (mm)",
    "robust_end_mm": "Robust scale at end (mm)",
    "max_normal_angle_deg": "Largest normal angle (degrees)",
    "arm_abduction_deg": "Arm abduction (degrees)",
    "forearm_abduction_deg": "Forearm abduction (degrees)",
    "leg_abduction_deg": "Leg abduction (degrees)",
    "pose_init": "Start from the estimated pose",
    "warmup_steps": "Learning-rate ramp (steps)",
    "converge_tol": "Convergence tolerance (relative energy change)",
    "hand_anterior_mm": "Hand prior spread in front of the thighs (mm)",
    # options: flags and per-kind settings
    "flag_below_iou": "Flag below IoU",
    "flag_mean_mm": "Flag above mean distance (mm)",
    "flag_p95_mm": "Flag above 95th percentile distance (mm)",
    "sex": "Sex",
    "height_m": "Stature (m)",
    "landmarks": "Landmarks",
    "use_study_masks": "Use the study's masks",
    "table_normal": "Table side",
    "smoothing_mm": "Smoothing (mm)",
    "threshold": "Body threshold (image units)",
    "channel": "Grayscale of a colour image",
    "free_form": "Free-form stage",
    "units": "Mesh units",
    "frame": "Mesh axes",
    "start_pose": "Start pose",
    # metrics
    "kind": "Fit",
    "flagged": "Flagged",
    "reason": "Reason",
    "iou": "Silhouette overlap (IoU)",
    "boundary_mm": "Mean boundary distance (mm)",
    "mean_mm": "Mean surface distance (mm)",
    "p95_mm": "95th percentile surface distance (mm)",
    "fit_to_scan_mean_mm": "Mean fit-to-scan distance (mm)",
    "fit_to_scan_p95_mm": "95th percentile fit-to-scan distance (mm)",
    "tight_mean_mm": "Mean distance, tight fit (mm)",
    "tight_p95_mm": "95th percentile distance, tight fit (mm)",
    "registered_mean_mm": "Mean distance, registered (mm)",
    "registered_p95_mm": "95th percentile distance, registered (mm)",
    "registered_to_scan_mean_mm": "Mean registered-to-scan distance (mm)",
    "registered_to_scan_p95_mm": "95th percentile registered-to-scan distance (mm)",
    "volume_l": "Body volume (L)",
    "tight_volume_l": "Body volume, tight fit (L)",
    "registered_volume_l": "Body volume, registered (L)",
    "target_volume_l": "Scan volume (L)",
    "volume_diff_pct": "Volume difference (%)",
    "registered_volume_diff_pct": "Volume difference, registered (%)",
    "target_closed": "Scan surface closed",
    "target_vertices": "Scan vertices",
    "target_faces": "Scan faces",
    "points": "Scan points",
    "seconds": "Time (s)",
    "iterations": "Iterations",
    "converged": "Converged",
}

#: unit suffix of a key -> unit shown
_UNITS = {"mm": "mm", "pct": "%", "l": "L", "deg": "degrees", "rad": "rad", "m": "m", "s": "s", "ml": "ml"}


def display_name(key: str) -> str:
    """What to show for option or metric ``key``: :data:`DISPLAY_NAMES`, else the key's
    words capitalised with its unit suffix as a unit (``"foo_bar_mm"`` -> ``"Foo bar (mm)"``)."""
    if key in DISPLAY_NAMES:
        return DISPLAY_NAMES[key]
    words = str(key).split("_")
    unit = _UNITS.get(words[-1]) if len(words) > 1 else None
    if unit:
        words = words[:-1]
    text = " ".join(w for w in words if w)
    text = text[:1].upper() + text[1:]
    return f"{text} ({unit})" if unit else text
