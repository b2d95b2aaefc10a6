"""A genuine, tiny nnU-Net v2 model folder for tests (tests/engine/segmentation and the
app's Segmentation menu): ``dataset.json``, a 3d_fullres ``plans.json`` (2-stage
PlainConvUNet, no norm, no nonlinearity, a non-trivial ``transpose_forward``) and a
checkpoint whose weights make the network the voxel-wise linear map ``logits = (0.5, z, -z)``
of the z-scored intensity ``z``: label 1 where ``z > 0.5``, 2 where ``z < -0.5``."""
import json

import numpy as np
import torch
from nnunetv2.training.nnUNetTrainer.nnUNetTrainer import nnUNetTrainer
from nnunetv2.utilities.plans_handling.plans_handler import PlansManager

SPACING_IJK = (2.0, 0.8, 0.8)  # mm; the coarse axis is i (x), so nnU-Net transposes it first
SHAPE = (16, 24, 20)  # (nz, ny, nx)
DATASET = {"channel_names": {"0": "MRI"}, "labels": {"background": 0, "SAT": 1, "liver": 2},
           "numTraining": 1, "file_ending": ".nii.gz", "name": "Dataset990_Tiny"}


def plans(architecture: dict | None = None) -> dict:
    zyx = list(SPACING_IJK[::-1])
    forward = [int(np.argmax(zyx))] + [a for a in range(3) if a != int(np.argmax(zyx))]
    backward = [forward.index(a) for a in range(3)]
    shape_t = [SHAPE[a] for a in forward]
    config = {
        "data_identifier": "nnUNetPlans_3d_fullres", "preprocessor_name": "DefaultPreprocessor",
        "batch_size": 2, "patch_size": [8, 16, 16], "median_image_size_in_voxels": shape_t,
        "spacing": [zyx[a] for a in forward],
        "normalization_schemes": ["ZScoreNormalization"], "use_mask_for_norm": [False],
        "resampling_fn_data": "resample_data_or_seg_to_shape",
        "resampling_fn_seg": "resample_data_or_seg_to_shape",
        "resampling_fn_data_kwargs": {"is_seg": False, "order": 3, "order_z": 0, "force_separate_z": None},
        "resampling_fn_seg_kwargs": {"is_seg": True, "order": 1, "order_z": 0, "force_separate_z": None},
        "resampling_fn_probabilities": "resample_data_or_seg_to_shape",
        "resampling_fn_probabilities_kwargs": {"is_seg": False, "order": 1, "order_z": 0,
                                               "force_separate_z": None},
        "batch_dice": False,
        "architecture": architecture or {
            "network_class_name": "dynamic_network_architectures.architectures.unet.PlainConvUNet",
            "arch_kwargs": {"n_stages": 2, "features_per_stage": [4, 8],
                            "conv_op": "torch.nn.modules.conv.Conv3d",
                            "kernel_sizes": [[3, 3, 3], [3, 3, 3]], "strides": [[1, 1, 1], [2, 2, 2]],
                            "n_conv_per_stage": [1, 1], "n_conv_per_stage_decoder": [1],
                            "conv_bias": True, "norm_op": None, "norm_op_kwargs": None,
                            "dropout_op": None, "dropout_op_kwargs": None,
                            "nonlin": None, "nonlin_kwargs": None},
            "_kw_requires_import": ["conv_op", "norm_op", "dropout_op", "nonlin"],
        },
    }
    return {"dataset_name": DATASET["name"], "plans_name": "nnUNetPlans",
            "original_median_spacing_after_transp": config["spacing"],
            "original_median_shape_after_transp": shape_t, "image_reader_writer": "SimpleITKIO",
            "transpose_forward": forward, "transpose_backward": backward,
            "configurations": {"3d_fullres": config}, "experiment_planner_used": "ExperimentPlanner",
            "label_manager": "LabelManager",
            "foreground_intensity_properties_per_channel": {
                "0": {"max": 2.0, "mean": 1.5, "median": 1.5, "min": 1.0, "percentile_00_5": 1.0,
                      "percentile_99_5": 2.0, "std": 0.3}}}


def write_model(folder):
    """A trained-model folder of one fold whose network computes logits (0.5, z, -z)."""
    folder.mkdir(parents=True)
    p = plans()
    (folder / "dataset.json").write_text(json.dumps(DATASET))
    (folder / "plans.json").write_text(json.dumps(p))
    pm = PlansManager(p)
    cm = pm.get_configuration("3d_fullres")
    n_out = pm.get_label_manager(DATASET).num_segmentation_heads
    net = nnUNetTrainer.build_network_architecture(pm, cm, 1, n_out, enable_deep_supervision=False)
    sd = {k: torch.zeros_like(v) for k, v in net.state_dict().items()}
    centre = (1, 1, 1)
    for prefix in ("", "decoder."):  # the decoder holds the encoder too
        sd[f"{prefix}encoder.stages.0.0.convs.0.conv.weight"][(0, 0) + centre] = 1.0  # pass z on
        sd[f"{prefix}encoder.stages.0.0.convs.0.all_modules.0.weight"][(0, 0) + centre] = 1.0
    f0 = p["configurations"]["3d_fullres"]["architecture"]["arch_kwargs"]["features_per_stage"][0]
    for name in ("conv", "all_modules.0"):  # decoder input = cat(upsampled, skip): skip channel 0
        sd[f"decoder.stages.0.convs.0.{name}.weight"][(0, f0) + centre] = 1.0
    seg_w, seg_b = sd["decoder.seg_layers.0.weight"], sd["decoder.seg_layers.0.bias"]
    seg_w[1, 0] = 1.0
    seg_w[2, 0] = -1.0
    seg_b[0] = 0.5
    net.load_state_dict(sd)  # checks every key and shape against nnU-Net's own network
    (folder / "fold_0").mkdir()
    torch.save({"network_weights": net.state_dict(), "trainer_name": "nnUNetTrainer",
                "init_args": {"plans": p, "configuration": "3d_fullres", "fold": 0,
                              "dataset_json": DATASET},
                "inference_allowed_mirroring_axes": (0, 1, 2)},
               folder / "fold_0" / "checkpoint_final.pth")
    return folder


PRIMUS = {"network_class_name": "dynamic_network_architectures.architectures.primus.Primus",
          "arch_kwargs": {"embed_dim": 864, "patch_embed_size": [8, 8, 8], "eva_depth": 16,
                          "eva_numheads": 12, "input_shape": [8, 16, 16]},
          "_kw_requires_import": []}


def expected_labels(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(labels the model must give, voxels away from the decision boundaries) for image ``a``."""
    x = a.astype(np.float64)
    z = (x - x.mean()) / max(x.std(), 1e-8)  # nnU-Net's ZScoreNormalization
    return np.where(z > 0.5, 1, np.where(z < -0.5, 2, 0)), np.abs(np.abs(z) - 0.5) > 1e-3
