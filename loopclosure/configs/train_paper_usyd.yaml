# The paper's recipe (MinkUNeXt-SI on USyd, spec C.1): full-width network, batch 2048 in chunks of 16,
# Adam 1e-3 / weight decay 1e-4, MultiStepLR at 250 and 350 of 400 epochs, TSAP (tau 0.01, 4 positives),
# positives 10 m, non-negatives 25 m, the four USyd test squares with a 10 m buffer. Point data.train at
# your copy of the weeks (one URI per week; any reader with positions works). GPUs: torchrun
#   torchrun --nproc_per_node=4 -m loopclosure.training loopclosure/configs/train_paper_usyd.yaml
seed: 42
epochs: 400
batch_size: 2048
chunk_size: 16
val_chunk_size: 16
val_every: 1
device: auto
out_dir: runs/minkunext_si_usyd
data:
  train: []                 # e.g. "usyd:/data/USyd/weeks/output_week01" ... (the 40 training weeks)
  min_spacing_m: 0.0        # the released USyd scans are already one every 5 m
  positive_radius_m: 10.0
  non_negative_radius_m: 25.0
  test_regions:             # 100 m squares, bottom-left (easting, northing) = (x, y)
    - box: [332530.0, -3750950.0, 332630.0, -3750850.0]
    - box: [332250.0, -3751240.0, 332350.0, -3751140.0]
    - box: [332630.0, -3751450.0, 332730.0, -3751350.0]
    - box: [332555.0, -3751125.0, 332655.0, -3751025.0]
  test_buffer_m: 10.0
model:
  width: 1.0
  decoder_stages: 3
  out_channels: 512
  keep_unused: true
preprocess:
  quantization: [0.1, 2.0, 1.875]
augment:
  space: cartesian          # "spherical" reproduces the authors' order (spec G.10)
optim:
  lr: 0.001
  weight_decay: 0.0001
  milestones: [250, 350]
  gamma: 0.1
