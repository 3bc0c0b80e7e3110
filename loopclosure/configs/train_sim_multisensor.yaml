# The shipped default weights (loopclosure/weights/minkunext_si_default.pt): a compact MinkUNeXt-SI trained on
# CPU on simulated multi-session campuses, every session rendered with two LiDARs and every LiDAR on two
# sessions of each world, so one model serves VLP-16, HDL-32E, HDL-64E and OS1-128. Deviations from the paper's
# recipe (loopclosure/configs/train_paper_usyd.yaml), all for a CPU budget of about 80 minutes: quarter width,
# coarser voxels, batch 32, 4 epochs, positives between scans of one LiDAR model.
# Run:  loopclosure train loopclosure/configs/train_sim_multisensor.yaml
seed: 42
epochs: 4
batch_size: 32              # paper: 2048 (one step per epoch would be too few here)
chunk_size: 32              # paper: 16; one chunk per batch, so one forward pass per step
val_chunk_size: 16
val_every: 1
device: auto
threads: 2
out_dir: runs/minkunext_si_sim
final_weights: null
resume: true
shuffle_points: true       # shuffle each scan before quantisation, as the authors do
data:
  train:
    - "sim:campus?seed=101&sessions=4&session=0&sensor=vlp16&length_m=400"
    - "sim:campus?seed=101&sessions=4&session=0&sensor=hdl64&length_m=400"
    - "sim:campus?seed=101&sessions=4&session=1&sensor=hdl32&length_m=400"
    - "sim:campus?seed=101&sessions=4&session=1&sensor=os1_128&length_m=400"
    - "sim:campus?seed=101&sessions=4&session=2&sensor=hdl64&length_m=400"
    - "sim:campus?seed=101&sessions=4&session=2&sensor=vlp16&length_m=400"
    - "sim:campus?seed=101&sessions=4&session=3&sensor=os1_128&length_m=400"
    - "sim:campus?seed=101&sessions=4&session=3&sensor=hdl32&length_m=400"
    - "sim:campus?seed=102&sessions=4&session=0&sensor=hdl32&length_m=400"
    - "sim:campus?seed=102&sessions=4&session=0&sensor=os1_128&length_m=400"
    - "sim:campus?seed=102&sessions=4&session=1&sensor=hdl64&length_m=400"
    - "sim:campus?seed=102&sessions=4&session=1&sensor=vlp16&length_m=400"
    - "sim:campus?seed=102&sessions=4&session=2&sensor=os1_128&length_m=400"
    - "sim:campus?seed=102&sessions=4&session=2&sensor=hdl32&length_m=400"
    - "sim:campus?seed=102&sessions=4&session=3&sensor=vlp16&length_m=400"
    - "sim:campus?seed=102&sessions=4&session=3&sensor=hdl64&length_m=400"
    - "sim:campus?seed=103&sessions=4&session=0&sensor=hdl64&length_m=400"
    - "sim:campus?seed=103&sessions=4&session=0&sensor=vlp16&length_m=400"
    - "sim:campus?seed=103&sessions=4&session=1&sensor=os1_128&length_m=400"
    - "sim:campus?seed=103&sessions=4&session=1&sensor=hdl32&length_m=400"
    - "sim:campus?seed=103&sessions=4&session=2&sensor=vlp16&length_m=400"
    - "sim:campus?seed=103&sessions=4&session=2&sensor=hdl64&length_m=400"
    - "sim:campus?seed=103&sessions=4&session=3&sensor=hdl32&length_m=400"
    - "sim:campus?seed=103&sessions=4&session=3&sensor=os1_128&length_m=400"
    - "sim:campus?seed=104&sessions=4&session=0&sensor=os1_128&length_m=400"
    - "sim:campus?seed=104&sessions=4&session=0&sensor=hdl32&length_m=400"
    - "sim:campus?seed=104&sessions=4&session=1&sensor=vlp16&length_m=400"
    - "sim:campus?seed=104&sessions=4&session=1&sensor=hdl64&length_m=400"
    - "sim:campus?seed=104&sessions=4&session=2&sensor=hdl32&length_m=400"
    - "sim:campus?seed=104&sessions=4&session=2&sensor=os1_128&length_m=400"
    - "sim:campus?seed=104&sessions=4&session=3&sensor=hdl64&length_m=400"
    - "sim:campus?seed=104&sessions=4&session=3&sensor=vlp16&length_m=400"
    - "sim:campus?seed=105&sessions=4&session=0&sensor=vlp16&length_m=400"
    - "sim:campus?seed=105&sessions=4&session=0&sensor=hdl64&length_m=400"
    - "sim:campus?seed=105&sessions=4&session=1&sensor=hdl32&length_m=400"
    - "sim:campus?seed=105&sessions=4&session=1&sensor=os1_128&length_m=400"
    - "sim:campus?seed=105&sessions=4&session=2&sensor=hdl64&length_m=400"
    - "sim:campus?seed=105&sessions=4&session=2&sensor=vlp16&length_m=400"
    - "sim:campus?seed=105&sessions=4&session=3&sensor=os1_128&length_m=400"
    - "sim:campus?seed=105&sessions=4&session=3&sensor=hdl32&length_m=400"
    - "sim:campus?seed=106&sessions=4&session=0&sensor=hdl32&length_m=400"
    - "sim:campus?seed=106&sessions=4&session=0&sensor=os1_128&length_m=400"
    - "sim:campus?seed=106&sessions=4&session=1&sensor=hdl64&length_m=400"
    - "sim:campus?seed=106&sessions=4&session=1&sensor=vlp16&length_m=400"
    - "sim:campus?seed=106&sessions=4&session=2&sensor=os1_128&length_m=400"
    - "sim:campus?seed=106&sessions=4&session=2&sensor=hdl32&length_m=400"
    - "sim:campus?seed=106&sessions=4&session=3&sensor=vlp16&length_m=400"
    - "sim:campus?seed=106&sessions=4&session=3&sensor=hdl64&length_m=400"
  val: []
  min_spacing_m: 4.0
  take_every: 1
  positive_radius_m: 10.0
  non_negative_radius_m: 25.0
  positives_same_sensor: true   # positives are same-LiDAR pairs, as in the per-sensor evaluation
  test_regions:             # validation places, held out with a 10 m buffer
    - world: "sim:campus?seed=101"
      box: [18.0, -165.0, 78.0, -105.0]
  test_buffer_m: 10.0
  cache_dir: ~/.cache/loopclosure/train
  loader_workers: 1         # augment and voxelise the next batches in a second process while a step trains
model:
  width: 0.25               # paper: 1.0 (43.5 M parameters; this is about 1.7 M)
  decoder_stages: 1         # paper: 3; pooling at tensor stride 8 instead of 2
  out_channels: 256         # paper: 512
  keep_unused: false
preprocess:
  coordinates: spherical
  feature: intensity
  quantization: [1.0, 4.0, 3.75]    # paper: [0.1 m, 2.0 deg, 1.875 deg]; coarser = ~10x fewer voxels
  max_range: 60.0
  equalize: always          # one intensity scale for all four sensors
augment:
  enabled: true
  space: cartesian
loss:
  tau: 0.01
  positives_per_query: 4
  similarity: euclidean
optim:
  lr: 0.001
  weight_decay: 0.0001
  milestones: [3]
  gamma: 0.1
