# NeRF-synthetic (Blender format), paper settings (ADELE App. A) on a GPU:
#   adele-train --config configs/nerf_synthetic.yaml --device cuda data.path=/path/to/nerf_synthetic/lego
# All hyperparameters not listed are the paper's defaults in adele/config.py.
# Metrics on this dataset: PSNR / SSIM on the test split.
name: nerf_synthetic

data:
  format: blender
  path: data/nerf_synthetic/lego   # override with data.path=...
  background: white                # RGBA composited on white; masks from alpha
  use_masks: true
  downscale: 1.0
