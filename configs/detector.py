"""Config of the RGB-D part detector (``mvpose_jax.detector``).

Train on an MVOR-layout dataset (synthetic or real)::

    python -m experiments.train_detector --config=configs/detector.py \
        --config.data.annotations=outputs/synth/annotations/mvor.json \
        --config.data.root=outputs/synth --workdir=outputs/train_detector

``--config=configs/detector.py:smoke`` shrinks everything (tiny model, a few steps);
``:rgb`` / ``:depth`` select the modality (combine as ``:smoke,rgb``). Every entry can be
overridden on the command line (``--config.model.width=32``).
"""

import ml_collections


def get_config(arg=None):
    args = set(arg.split(",")) if arg else set()
    c = ml_collections.ConfigDict()
    c.seed = 0

    c.data = ml_collections.ConfigDict()
    c.data.annotations = ""  # MVOR-layout annotation JSON
    c.data.root = ""  # dataset root with dayN/camM/{color,depth}/
    c.data.modality = "rgbd"  # "rgbd" | "rgb" | "depth"
    c.data.scale = 0.85  # input scale (the paper's 85 %)
    c.data.days = ()  # with annotations: only these recording days are read; () = all
    c.data.val_days = (-1,)  # days held out for validation; -1 = the last day
    c.data.val_fraction = 0.15  # with a single day: the last fraction of frames
    c.data.max_persons = 8
    c.data.max_frames = -1  # -1 = all
    c.data.corpus = ""  # a corpus manifest (configs/corpus.py); replaces annotations/root
    c.data.crop = (0, 0)  # training windows (h, w) in network pixels; (0, 0) = whole images
    c.data.depth_norm = "metres"  # "metres" | "centred" (minus the view's median depth)

    c.model = ml_collections.ConfigDict()
    c.model.arch = "resnet50"  # resnet18 | resnet34 | resnet50 | resnet101 | tiny
    c.model.width = 64
    c.model.backbone_stride = 8  # 8: dilated last stages | 16, 32: strided, decoder to 8
    c.model.decoder_width = 64  # channels of that decoder (backbone_stride > 8)
    c.model.locref = False
    c.model.limb_fields = False  # the limb head: a part affinity field per tree edge
    c.model.head_bias_init = -4.0
    c.model.init_torchvision = ""  # path to a torchvision ResNet state_dict (.pth/.pt/.npz)
    c.model.init_from = ""  # a weights-only export of the same architecture (warm start)
    c.model.calibration = (1.0, 0.0)  # (slope, offset) of the logits; fitted after training

    c.aug = ml_collections.ConfigDict()
    c.aug.flip = 0.5
    c.aug.scale_jitter = 0.15
    c.aug.shift = 0.08
    c.aug.color_jitter = 0.25
    c.aug.depth_scale_jitter = 0.02
    c.aug.depth_noise_mm = 8.0
    c.aug.depth_dropout = 0.02
    c.aug.person_crop = 0.9  # training windows centred on a person (else anywhere)
    c.aug.centre_jitter = 0.15  # of the window size

    c.optim = ml_collections.ConfigDict()
    c.optim.name = "adam"  # "adam" (from scratch) | "sgd" (paper fine-tuning)
    c.optim.lr = 1e-3  # adapted layers (stem + heads)
    c.optim.backbone_lr_mult = 1.0  # 0.1 for the paper's 5e-5 / 5e-6 fine-tuning
    c.optim.schedule = "warmup_cosine"  # | "constant"
    c.optim.warmup_steps = 100
    c.optim.end_lr_fraction = 0.01
    c.optim.weight_decay = 1e-4
    c.optim.momentum = 0.9
    c.optim.grad_clip = 10.0

    c.train = ml_collections.ConfigDict()
    c.train.steps = 5000
    c.train.batch_size = 8
    c.train.radius = 15.0  # positive radius, network-input pixels
    c.train.neg_ratio = 3.0
    c.train.locref_weight = 0.05
    c.train.limb_weight = 1.0  # weight of the masked L2 limb-field loss (limb head only)
    # Half-width of a limb in the field targets, network pixels. Chosen on the val rigs
    # (docs/detector.md): continuing the shipped RGB-D detector 2,000 steps at 8 / 16 / 24
    # gave 3DPS val PCK 71.3 / 72.0 / 71.8; the shipped one was continued at 16.
    c.train.limb_width = 16.0
    c.train.log_every = 10
    c.train.eval_every = 500
    c.train.ckpt_every = 500
    c.train.max_to_keep = 3
    c.train.prefetch = 2  # batches built ahead on a background thread (0: none)

    if "finetune" in args:  # the paper's recipe from pretrained weights
        c.optim.name = "sgd"
        c.optim.lr = 5e-5
        c.optim.backbone_lr_mult = 0.1
        c.optim.schedule = "constant"
        c.optim.weight_decay = 1e-4
        c.train.batch_size = 2
        c.train.steps = 50000
    if "shipped" in args:  # the small CPU-trained models in mvpose_jax/assets/detector_*
        c.model.arch = "resnet18"
        c.model.width = 16
        c.data.scale = 0.4  # 192 x 256 network input for 480 x 640 images
        c.train.radius = 15.0 * 0.4 / 0.85  # the paper's 15 px at 0.85, rescaled
        c.train.batch_size = 8
        c.train.steps = 300
        c.optim.lr = 2e-3
        c.optim.warmup_steps = 30
        c.train.eval_every = 100000  # evaluate at the end only
        c.train.ckpt_every = 100
    if "corpus" in args:  # CPU recipe on the rendered corpus: person-centred windows
        c.model.arch = "resnet18"
        c.model.width = 16
        c.data.corpus = "outputs/corpus/corpus.json"
        c.data.scale = 0.5  # 240 x 320 network input for 480 x 640 images
        c.data.crop = (160, 160)
        c.train.radius = 15.0 * 0.5 / 0.85  # the paper's 15 px at 0.85, rescaled
        c.train.batch_size = 16
        c.train.steps = 6000
        c.optim.lr = 2e-3
        c.optim.warmup_steps = 200
        c.train.eval_every = 500
        c.train.ckpt_every = 250
    if "smoke" in args:
        c.model.arch = "tiny"
        c.model.width = 8
        c.data.scale = 0.25
        c.data.max_frames = 6
        c.train.steps = 6
        c.train.batch_size = 2
        c.train.log_every = 1
        c.train.eval_every = 3
        c.train.ckpt_every = 3
        c.optim.warmup_steps = 2
    for m in ("rgb", "depth", "rgbd"):
        if m in args:
            c.data.modality = m
    unknown = args - {"finetune", "shipped", "corpus", "smoke", "rgb", "depth", "rgbd"}
    if unknown:
        raise ValueError(f"configs/detector.py: unknown variants {sorted(unknown)}")
    return c
