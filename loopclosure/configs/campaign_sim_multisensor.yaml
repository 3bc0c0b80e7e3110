# A long, low-priority continuation of the shipped weights' training (train_sim_multisensor.yaml): same data and
# model, warm-started from the installed default weights, checkpointed every 20 steps into the cache so that a
# stopped run resumes exactly where it was. Recipe of the runs that made the shipped weights (the model card's
# stages 2-5): every cloud turned about its sensor by up to 180 deg and moved ~2 m sideways, positives across
# LiDAR models too; stages 3 and 4 doubled the batch to 64, then 128 (the truncated smooth-AP loss ranks each query
# against the rest of its batch), each better than the one before on the validation worlds; stage 5 doubled the
# places (twelve training worlds instead of six) and gained 6-8 points of R@1 on every LiDAR. This run (v6) doubles
# them again: 24 training worlds (101-124), batch 128, lr 5e-4, x0.1 after epoch 4, 6 epochs.
# Run in the background:  make campaign   (nice 19, one thread; `touch OUT_DIR/PAUSE` holds it)
# Then:  python -m eval.bench.recall --split val --weights ~/.cache/loopclosure/campaign/sim_multisensor_v6/final.pt
seed: 44
epochs: 6
batch_size: 128
chunk_size: 32
val_chunk_size: 16
val_every: 1
device: auto
threads: 1
out_dir: ~/.cache/loopclosure/campaign/sim_multisensor_v6
final_weights: null
resume: true
init_weights: default
checkpoint_every_steps: 20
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
    - "sim:campus?seed=107&sessions=4&session=0&sensor=vlp16&length_m=400"
    - "sim:campus?seed=107&sessions=4&session=0&sensor=hdl64&length_m=400"
    - "sim:campus?seed=107&sessions=4&session=1&sensor=hdl32&length_m=400"
    - "sim:campus?seed=107&sessions=4&session=1&sensor=os1_128&length_m=400"
    - "sim:campus?seed=107&sessions=4&session=2&sensor=hdl64&length_m=400"
    - "sim:campus?seed=107&sessions=4&session=2&sensor=vlp16&length_m=400"
    - "sim:campus?seed=107&sessions=4&session=3&sensor=os1_128&length_m=400"
    - "sim:campus?seed=107&sessions=4&session=3&sensor=hdl32&length_m=400"
    - "sim:campus?seed=108&sessions=4&session=0&sensor=hdl32&length_m=400"
    - "sim:campus?seed=108&sessions=4&session=0&sensor=os1_128&length_m=400"
    - "sim:campus?seed=108&sessions=4&session=1&sensor=hdl64&length_m=400"
    - "sim:campus?seed=108&sessions=4&session=1&sensor=vlp16&length_m=400"
    - "sim:campus?seed=108&sessions=4&session=2&sensor=os1_128&length_m=400"
    - "sim:campus?seed=108&sessions=4&session=2&sensor=hdl32&length_m=400"
    - "sim:campus?seed=108&sessions=4&session=3&sensor=vlp16&length_m=400"
    - "sim:campus?seed=108&sessions=4&session=3&sensor=hdl64&length_m=400"
    - "sim:campus?seed=109&sessions=4&session=0&sensor=vlp16&length_m=400"
    - "sim:campus?seed=109&sessions=4&session=0&sensor=hdl64&length_m=400"
    - "sim:campus?seed=109&sessions=4&session=1&sensor=hdl32&length_m=400"
    - "sim:campus?seed=109&sessions=4&session=1&sensor=os1_128&length_m=400"
    - "sim:campus?seed=109&sessions=4&session=2&sensor=hdl64&length_m=400"
    - "sim:campus?seed=109&sessions=4&session=2&sensor=vlp16&length_m=400"
    - "sim:campus?seed=109&sessions=4&session=3&sensor=os1_128&length_m=400"
    - "sim:campus?seed=109&sessions=4&session=3&sensor=hdl32&length_m=400"
    - "sim:campus?seed=110&sessions=4&session=0&sensor=hdl32&length_m=400"
    - "sim:campus?seed=110&sessions=4&session=0&sensor=os1_128&length_m=400"
    - "sim:campus?seed=110&sessions=4&session=1&sensor=hdl64&length_m=400"
    - "sim:campus?seed=110&sessions=4&session=1&sensor=vlp16&length_m=400"
    - "sim:campus?seed=110&sessions=4&session=2&sensor=os1_128&length_m=400"
    - "sim:campus?seed=110&sessions=4&session=2&sensor=hdl32&length_m=400"
    - "sim:campus?seed=110&sessions=4&session=3&sensor=vlp16&length_m=400"
    - "sim:campus?seed=110&sessions=4&session=3&sensor=hdl64&length_m=400"
    - "sim:campus?seed=111&sessions=4&session=0&sensor=vlp16&length_m=400"
    - "sim:campus?seed=111&sessions=4&session=0&sensor=hdl64&length_m=400"
    - "sim:campus?seed=111&sessions=4&session=1&sensor=hdl32&length_m=400"
    - "sim:campus?seed=111&sessions=4&session=1&sensor=os1_128&length_m=400"
    - "sim:campus?seed=111&sessions=4&session=2&sensor=hdl64&length_m=400"
    - "sim:campus?seed=111&sessions=4&session=2&sensor=vlp16&length_m=400"
    - "sim:campus?seed=111&sessions=4&session=3&sensor=os1_128&length_m=400"
    - "sim:campus?seed=111&sessions=4&session=3&sensor=hdl32&length_m=400"
    - "sim:campus?seed=112&sessions=4&session=0&sensor=hdl32&length_m=400"
    - "sim:campus?seed=112&sessions=4&session=0&sensor=os1_128&length_m=400"
    - "sim:campus?seed=112&sessions=4&session=1&sensor=hdl64&length_m=400"
    - "sim:campus?seed=112&sessions=4&session=1&sensor=vlp16&length_m=400"
    - "sim:campus?seed=112&sessions=4&session=2&sensor=os1_128&length_m=400"
    - "sim:campus?seed=112&sessions=4&session=2&sensor=hdl32&length_m=400"
    - "sim:campus?seed=112&sessions=4&session=3&sensor=vlp16&length_m=400"
    - "sim:campus?seed=112&sessions=4&session=3&sensor=hdl64&length_m=400"
    - "sim:campus?seed=113&sessions=4&session=0&sensor=vlp16&length_m=400"
    - "sim:campus?seed=113&sessions=4&session=0&sensor=hdl64&length_m=400"
    - "sim:campus?seed=113&sessions=4&session=1&sensor=hdl32&length_m=400"
    - "sim:campus?seed=113&sessions=4&session=1&sensor=os1_128&length_m=400"
    - "sim:campus?seed=113&sessions=4&session=2&sensor=hdl64&length_m=400"
    - "sim:campus?seed=113&sessions=4&session=2&sensor=vlp16&length_m=400"
    - "sim:campus?seed=113&sessions=4&session=3&sensor=os1_128&length_m=400"
    - "sim:campus?seed=113&sessions=4&session=3&sensor=hdl32&length_m=400"
    - "sim:campus?seed=114&sessions=4&session=0&sensor=hdl32&length_m=400"
    - "sim:campus?seed=114&sessions=4&session=0&sensor=os1_128&length_m=400"
    - "sim:campus?seed=114&sessions=4&session=1&sensor=hdl64&length_m=400"
    - "sim:campus?seed=114&sessions=4&session=1&sensor=vlp16&length_m=400"
    - "sim:campus?seed=114&sessions=4&session=2&sensor=os1_128&length_m=400"
    - "sim:campus?seed=114&sessions=4&session=2&sensor=hdl32&length_m=400"
    - "sim:campus?seed=114&sessions=4&session=3&sensor=vlp16&length_m=400"
    - "sim:campus?seed=114&sessions=4&session=3&sensor=hdl64&length_m=400"
    - "sim:campus?seed=115&sessions=4&session=0&sensor=vlp16&length_m=400"
    - "sim:campus?seed=115&sessions=4&session=0&sensor=hdl64&length_m=400"
    - "sim:campus?seed=115&sessions=4&session=1&sensor=hdl32&length_m=400"
    - "sim:campus?seed=115&sessions=4&session=1&sensor=os1_128&length_m=400"
    - "sim:campus?seed=115&sessions=4&session=2&sensor=hdl64&length_m=400"
    - "sim:campus?seed=115&sessions=4&session=2&sensor=vlp16&length_m=400"
    - "sim:campus?seed=115&sessions=4&session=3&sensor=os1_128&length_m=400"
    - "sim:campus?seed=115&sessions=4&session=3&sensor=hdl32&length_m=400"
    - "sim:campus?seed=116&sessions=4&session=0&sensor=hdl32&length_m=400"
    - "sim:campus?seed=116&sessions=4&session=0&sensor=os1_128&length_m=400"
    - "sim:campus?seed=116&sessions=4&session=1&sensor=hdl64&length_m=400"
    - "sim:campus?seed=116&sessions=4&session=1&sensor=vlp16&length_m=400"
    - "sim:campus?seed=116&sessions=4&session=2&sensor=os1_128&length_m=400"
    - "sim:campus?seed=116&sessions=4&session=2&sensor=hdl32&length_m=400"
    - "sim:campus?seed=116&sessions=4&session=3&sensor=vlp16&length_m=400"
    - "sim:campus?seed=116&sessions=4&session=3&sensor=hdl64&length_m=400"
    - "sim:campus?seed=117&sessions=4&session=0&sensor=vlp16&length_m=400"
    - "sim:campus?seed=117&sessions=4&session=0&sensor=hdl64&length_m=400"
    - "sim:campus?seed=117&sessions=4&session=1&sensor=hdl32&length_m=400"
    - "sim:campus?seed=117&sessions=4&session=1&sensor=os1_128&length_m=400"
    - "sim:campus?seed=117&sessions=4&session=2&sensor=hdl64&length_m=400"
    - "sim:campus?seed=117&sessions=4&session=2&sensor=vlp16&length_m=400"
    - "sim:campus?seed=117&sessions=4&session=3&sensor=os1_128&length_m=400"
    - "sim:campus?seed=117&sessions=4&session=3&sensor=hdl32&length_m=400"
    - "sim:campus?seed=118&sessions=4&session=0&sensor=hdl32&length_m=400"
    - "sim:campus?seed=118&sessions=4&session=0&sensor=os1_128&length_m=400"
    - "sim:campus?seed=118&sessions=4&session=1&sensor=hdl64&length_m=400"
    - "sim:campus?seed=118&sessions=4&session=1&sensor=vlp16&length_m=400"
    - "sim:campus?seed=118&sessions=4&session=2&sensor=os1_128&length_m=400"
    - "sim:campus?seed=118&sessions=4&session=2&sensor=hdl32&length_m=400"
    - "sim:campus?seed=118&sessions=4&session=3&sensor=vlp16&length_m=400"
    - "sim:campus?seed=118&sessions=4&session=3&sensor=hdl64&length_m=400"
    - "sim:campus?seed=119&sessions=4&session=0&sensor=vlp16&length_m=400"
    - "sim:campus?seed=119&sessions=4&session=0&sensor=hdl64&length_m=400"
    - "sim:campus?seed=119&sessions=4&session=1&sensor=hdl32&length_m=400"
    - "sim:campus?seed=119&sessions=4&session=1&sensor=os1_128&length_m=400"
    - "sim:campus?seed=119&sessions=4&session=2&sensor=hdl64&length_m=400"
    - "sim:campus?seed=119&sessions=4&session=2&sensor=vlp16&length_m=400"
    - "sim:campus?seed=119&sessions=4&session=3&sensor=os1_128&length_m=400"
    - "sim:campus?seed=119&sessions=4&session=3&sensor=hdl32&length_m=400"
    - "sim:campus?seed=120&sessions=4&session=0&sensor=hdl32&length_m=400"
    - "sim:campus?seed=120&sessions=4&session=0&sensor=os1_128&length_m=400"
    - "sim:campus?seed=120&sessions=4&session=1&sensor=hdl64&length_m=400"
    - "sim:campus?seed=120&sessions=4&session=1&sensor=vlp16&length_m=400"
    - "sim:campus?seed=120&sessions=4&session=2&sensor=os1_128&length_m=400"
    - "sim:campus?seed=120&sessions=4&session=2&sensor=hdl32&length_m=400"
    - "sim:campus?seed=120&sessions=4&session=3&sensor=vlp16&length_m=400"
    - "sim:campus?seed=120&sessions=4&session=3&sensor=hdl64&length_m=400"
    - "sim:campus?seed=121&sessions=4&session=0&sensor=vlp16&length_m=400"
    - "sim:campus?seed=121&sessions=4&session=0&sensor=hdl64&length_m=400"
    - "sim:campus?seed=121&sessions=4&session=1&sensor=hdl32&length_m=400"
    - "sim:campus?seed=121&sessions=4&session=1&sensor=os1_128&length_m=400"
    - "sim:campus?seed=121&sessions=4&session=2&sensor=hdl64&length_m=400"
    - "sim:campus?seed=121&sessions=4&session=2&sensor=vlp16&length_m=400"
    - "sim:campus?seed=121&sessions=4&session=3&sensor=os1_128&length_m=400"
    - "sim:campus?seed=121&sessions=4&session=3&sensor=hdl32&length_m=400"
    - "sim:campus?seed=122&sessions=4&session=0&sensor=hdl32&length_m=400"
    - "sim:campus?seed=122&sessions=4&session=0&sensor=os1_128&length_m=400"
    - "sim:campus?seed=122&sessions=4&session=1&sensor=hdl64&length_m=400"
    - "sim:campus?seed=122&sessions=4&session=1&sensor=vlp16&length_m=400"
    - "sim:campus?seed=122&sessions=4&session=2&sensor=os1_128&length_m=400"
    - "sim:campus?seed=122&sessions=4&session=2&sensor=hdl32&length_m=400"
    - "sim:campus?seed=122&sessions=4&session=3&sensor=vlp16&length_m=400"
    - "sim:campus?seed=122&sessions=4&session=3&sensor=hdl64&length_m=400"
    - "sim:campus?seed=123&sessions=4&session=0&sensor=vlp16&length_m=400"
    - "sim:campus?seed=123&sessions=4&session=0&sensor=hdl64&length_m=400"
    - "sim:campus?seed=123&sessions=4&session=1&sensor=hdl32&length_m=400"
    - "sim:campus?seed=123&sessions=4&session=1&sensor=os1_128&length_m=400"
    - "sim:campus?seed=123&sessions=4&session=2&sensor=hdl64&length_m=400"
    - "sim:campus?seed=123&sessions=4&session=2&sensor=vlp16&length_m=400"
    - "sim:campus?seed=123&sessions=4&session=3&sensor=os1_128&length_m=400"
    - "sim:campus?seed=123&sessions=4&session=3&sensor=hdl32&length_m=400"
    - "sim:campus?seed=124&sessions=4&session=0&sensor=hdl32&length_m=400"
    - "sim:campus?seed=124&sessions=4&session=0&sensor=os1_128&length_m=400"
    - "sim:campus?seed=124&sessions=4&session=1&sensor=hdl64&length_m=400"
    - "sim:campus?seed=124&sessions=4&session=1&sensor=vlp16&length_m=400"
    - "sim:campus?seed=124&sessions=4&session=2&sensor=os1_128&length_m=400"
    - "sim:campus?seed=124&sessions=4&session=2&sensor=hdl32&length_m=400"
    - "sim:campus?seed=124&sessions=4&session=3&sensor=vlp16&length_m=400"
    - "sim:campus?seed=124&sessions=4&session=3&sensor=hdl64&length_m=400"
  val: []
  min_spacing_m: 4.0
  take_every: 1
  positive_radius_m: 10.0
  non_negative_radius_m: 25.0
  positives_same_sensor: false  # near scans of another LiDAR are positives too (the cross-sensor condition)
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
  element_yaw_deg: 180.0    # each cloud turned about its sensor: pairs differ in heading
  element_shift_m: 2.0      # and moved sideways: pairs differ in lane
loss:
  tau: 0.01
  positives_per_query: 4
  similarity: euclidean
optim:
  lr: 0.0005
  weight_decay: 0.0001
  milestones: [4]
  gamma: 0.1
