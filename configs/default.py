"""Every knob of training and evaluation; the other configs import this one and edit it.

  python train.py --config=configs/default.py --workdir=/tmp/srh --config.batch_size=2

Values here are the paper's Scene Flow recipe (see configs/sceneflow.py for the data).
"""

import math

import ml_collections


def get_config():
  """Returns the default ml_collections.ConfigDict."""
  config = ml_collections.ConfigDict()
  config.seed = 0

  # Model (srh_jax.models.SRHNet fields); max_disp is the disparity range D of training.
  config.max_disp = 192
  config.model = ml_collections.ConfigDict()
  config.model.aggregation = "srh"  # "srh", "stacked_gru" or "cnn3d"
  config.model.remat = "step"  # "none", "step" or "nested"
  # Also rematerialise the feature extractor's blocks: fewer buffer bytes for a little more
  # time per step (one more forward of the features; measured in docs/performance.md).
  config.model.remat_features = True
  # "streaming" (the default) or "volume": the same soft-argmin (within 1e-3 px, and its
  # gradient), without the (D + 1) x H x W volume in evaluation or training.
  config.model.regression = "streaming"
  config.model.dtype = "float32"  # "float32" or "bfloat16"
  # Where the 2-D convolutions run: "auto" (oneDNN on one CPU device where its library builds,
  # see srh_jax/ops/onednn.py; XLA elsewhere), "xla" or "onednn". The same function.
  config.model.conv_backend = "auto"
  # Evaluation BatchNorm statistics: "running" (the release) or "per_image" (each image's own,
  # what training at batch 1 normalises with; srh_jax.models.features).
  config.model.batch_norm = "running"

  # Data (srh_jax.data.datasets.build(config.data, split); the accepted roots and the splits
  # of each dataset are in that module's docstring).
  config.data = ml_collections.ConfigDict()
  # "synthetic", "sceneflow", "flyingthings_subset", "kitti2015", "kitti2012", "middlebury",
  # "eth3d" or "folder" (left/, right/, optional disparity/ with the images' file stems).
  config.data.name = "synthetic"
  config.data.root = ""  # the dataset's directory ("" for synthetic)
  config.data.sceneflow_pass = "cleanpass"  # pass of the train split: "cleanpass" or "finalpass"
  config.data.sceneflow_eval_pass = "finalpass"  # pass of the val and test splits
  # val = this many FlyingThings3D TEST pairs, evenly spaced (0: all of TEST; test is all 4,370).
  config.data.sceneflow_val_size = 400
  config.data.kitti_gt = "occ"  # KITTI ground truth: "occ" (all pixels) or "noc" (non-occluded)
  # True: train leaves out the literature's validation ids (folders.KITTI2015_VAL /
  # KITTI2012_VAL); False: train is every training pair, as for a benchmark submission.
  config.data.kitti_val_holdout = True
  # "Q", "H", "F" (MiddEval3) or "full" (the 2014 full-size scenes, perfect calibration).
  config.data.middlebury_resolution = "Q"
  # Synthetic pairs (srh_jax.data.synthetic.generate): train, val, test, val_ood and val_detail
  # draw with seeds synthetic_seed + 0, 1, 2, 3, 4.
  config.data.synthetic_seed = 0
  config.data.synthetic_length = 100_000  # pairs of the train split
  config.data.synthetic_val_length = 200  # pairs of each of val, test, val_ood and val_detail
  config.data.synthetic_height = 288
  config.data.synthetic_width = 640
  config.data.synthetic_max_disp = 192  # every disparity lies in [0, synthetic_max_disp)
  config.data.synthetic_integer_disparity = False  # round the ground truth to whole pixels
  # View-dependent camera effects (exposure, gamma, colour, blur, noise, JPEG, highlights).
  config.data.synthetic_photometry = True
  config.data.synthetic_noise_std = 2.0  # sensor noise, in uint8 levels
  # Scene options of the training style's splits (train, val, test; the held-out val_ood and
  # val_detail stay fixed); 0 everywhere is the generator's original scenes.
  # Mean number of extra small and thin objects per scene (radius 1-12 px, twigs, short wires).
  config.data.synthetic_small_objects = 0
  # Chance that a scene is drawn at a scale in [1/2, 1): smaller objects, thinner parts, finer
  # textures (disparities unchanged).
  config.data.synthetic_scale_jitter = 0.0
  config.data.synthetic_relief = 0.0  # chance per object of fine disparity relief (std 0.2-1.5 px)
  # Chance of 1-3 patches covering one view only; the pixels they hide, or hide the match of,
  # are invalid.
  config.data.synthetic_occluders = 0.0
  # Training augmentation (srh_jax.data.transforms.augment); all off is the release's recipe
  # (a random crop only).
  config.data.augment = ml_collections.ConfigDict()
  config.data.augment.photometric = False  # colour jitter
  config.data.augment.brightness = 0.4  # factor drawn from [1 - x, 1 + x]
  config.data.augment.contrast = 0.4  # factor drawn from [1 - x, 1 + x]
  config.data.augment.saturation = 0.4  # factor drawn from [1 - x, 1 + x]
  config.data.augment.hue = 0.5 / math.pi  # shift drawn from [-x, x], in fractions of the circle
  config.data.augment.gamma = (0.8, 1.2)  # (low, high) exponent range
  config.data.augment.asymmetric_prob = 0.2  # probability that the views get independent jitter
  config.data.augment.occlusion = False  # a random patch of the right view covered
  config.data.augment.occlusion_prob = 0.5  # probability per sample
  config.data.augment.occlusion_size = (50, 100)  # (low, high) side length, px
  config.data.augment.scaling = False  # random rescaling (disparity scaled with the width)
  config.data.augment.scale_log2 = (-0.2, 0.4)  # (low, high) range of log2 of the scale
  config.train_split = "train"
  config.eval_split = "test"
  # Further splits evaluated during training beside eval_split (e.g. ("val_ood",) for the
  # synthetic data's out-of-style validation); logged per split.
  config.extra_eval_splits = ()
  config.crop_size = (256, 576)  # (height, width), multiples of 16, each >= 256
  config.batch_size = 3  # global, over all devices and hosts
  config.num_workers = 0  # data-loading worker processes (0: in the main process)

  # Optimisation: Adam, optionally piecewise-constant learning rate, optional clipping.
  config.num_epochs = 10
  config.num_train_steps = -1  # > 0 overrides num_epochs
  config.learning_rate = 1e-3
  config.lr_drop_epochs = ()  # epochs after which the learning rate is multiplied by lr_drop_factor
  config.lr_drop_factor = 0.1
  config.adam_b1 = 0.9
  config.adam_b2 = 0.999
  config.grad_clip_norm = 0.0  # > 0 clips the global gradient norm
  # One weight per head: (d1, d2) for "srh"; (d,) for "stacked_gru"; (d1, d2, d3) for "cnn3d".
  config.loss_weights = (0.4, 1.2)
  # A loss on each head's distribution over disparities beside the smooth L1: this weight times
  # KL(q || p), q a Laplacian of scale distribution_loss_scale px around the ground truth
  # (srh_jax/train/losses.py). 0 trains with the release's loss only. It holds the full-resolution
  # (B, D + 1, H, W) distribution, so training memory grows with D whatever model.regression is.
  config.distribution_loss_weight = 0.0
  config.distribution_loss_scale = 1.0

  # Initialisation for fine-tuning: a checkpoint directory whose params and batch_stats are
  # loaded (the optimizer starts afresh); "" trains from scratch.
  config.init_checkpoint = ""

  # Logging, evaluation and checkpoints (steps are optimizer steps).
  config.log_every_steps = 50
  config.eval_every_steps = 5000  # 0: only at the end
  config.num_eval_images = 200  # images evaluated during training (-1: the whole split)
  config.num_eval_images_to_log = 3  # disparity and error images written to TensorBoard
  config.eval_max_disp = -1  # disparity range at test time (-1: max_disp)
  # Test-time resize factors (srh_jax.predict's scale; (1,): the release's protocol; several:
  # each pixel from the factor whose disparity distribution is narrowest).
  config.eval_scale = (1.0,)
  config.eval_aggregate = "pooled"  # top-level metrics: "pooled" over pixels or "mean_over_images"
  config.checkpoint_every_steps = 2000
  config.keep_checkpoints = 3
  # Also keep for good each checkpoint whose step is a multiple of this (0: none); a multiple
  # of checkpoint_every_steps.
  config.keep_checkpoint_every_steps = 0
  config.progress_bar = True
  # On CPU, compile the train step with XLA's memory-optimised scheduler: it keeps the
  # backward pass's recomputation and transposes from being hoisted into the forward
  # (fewer buffer bytes; measured in docs/performance.md).
  config.cpu_memory_scheduler = True

  # Multi-process training (srh_jax/train/sharding.py): call jax.distributed.initialize() with the
  # fields below that are set; the unset ones ("", -1) are detected from the environment (SLURM,
  # Open MPI, Cloud TPU). Elsewhere set all three, e.g. 127.0.0.1:12345, 2 and 0 / 1 for two
  # processes on one machine. On CPU the processes communicate through gloo.
  config.distributed = False
  config.coordinator_address = ""  # "host:port" of process 0's coordination service
  config.num_processes = -1
  config.process_id = -1  # this process's index in [0, num_processes)
  return config
