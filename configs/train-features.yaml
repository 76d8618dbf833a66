# facesynth train-features: embed a training manifest (and its renders), pool each image's views,
# fit PCA + power normalization + L2 and save <out>/projection.npz (+ train_report.json).
#   facesynth train-features --config configs/train-features.yaml --manifest train.csv --out model/
# The run section (workers, shards, resume) comes from the command line: --workers, --num-shards, ...

io:
  # training manifest (CSV/TSV with a path column, a plain list, or an IJB-A metadata CSV)
  manifest: null
  # folder relative manifest paths resolve against (null: the manifest's folder)
  root: null
  # landmarks of the real images: a `facesynth landmarks` output folder, one of its .npz files, or
  # a folder of .pts files; faces are aligned from them (images without: the detector chain)
  landmarks: null
  # render output folder(s) of the same manifest (null: real images only)
  renders: null
  # output folder
  out: null
  # feature cache folder (null: <out>/features)
  cache: null

train:
  # views pooled per training image by element-wise mean: real, aligned, renders, all, or
  # view-name patterns (e.g. '*y40*') joined by +
  views: real
  # also fit a yaw model on every rendered view of the training images (their |yaw| is the
  # render's target) and write <out>/yaw_model.npz: evaluate's io.yaw_model reads the pose of
  # photos without a recorded pose (profiles the landmarks gate refused) for match: cross variants
  # (needs io.renders)
  yaw_model: false

embed:
  # feature extractor: dlib-resnet (128-D, offline, from face-recognition-models) or onnx
  embedder: dlib-resnet
  # dlib-resnet: what runs the network: auto (dlib's weights converted once to ONNX under
  # $FACESYNTH_CACHE and run by onnxruntime, else OpenCV DNN; dlib with a logged reason if neither
  # loads), onnxruntime, opencv, or dlib (the reference; needed for jitters)
  engine: auto
  # face in real images: auto = aligned from its 68 landmarks (io.landmarks or the manifest's
  # landmarks column), else from those the landmarks stage's detector chain finds (manifest box
  # first), else a centred box; detect = the detector chain, then the centred box; box; center
  face: auto
  # face in rendered views: auto = aligned from the landmarks the render index records (older
  # renders: HOG, else the centred box); detect = HOG, then the centred box; center
  render_face: auto
  # rendered views aligned from their recorded landmarks: 68 = dlib's 68-point chip of them (the 51
  # from the brows down; a 55-75 deg view's far eye corners lie beside the nose), 5 = dlib's 5 of them
  render_points: 68
  # HOG of rendered views without landmarks: upsampling tried when the plain detector finds nothing
  upsample: 1
  # which detection when several faces are found: largest or center (closest to the image centre)
  select: largest
  # side of the centred fallback box as a fraction of the image's shorter side
  center_box: 0.45
  # the same for rendered views (the default bake frames the face in ~0.49 of a 224x224 view)
  render_center_box: 0.49
  # refuse larger images (decompression bombs)
  max_pixels: 100000000
  # average each image's features with its mirror image's (test-time flip augmentation; measured
  # +0.6% LFW View 1 accuracy with dlib-resnet; false saves a chip and a network pass per image)
  flip: true
  # dlib-resnet: average over this many random jitters (0 = none; > 0 runs on dlib, one more pass each)
  jitters: 0
  # padding of the aligned chip around the landmarks (dlib-resnet was trained with 0.25)
  chip_padding: 0.25
  # onnx: path of the .onnx face model (e.g. an ArcFace export)
  onnx_model: null
  # onnx: network input [width, height] in pixels
  onnx_input_size: [112, 112]
  # onnx: channel order the model expects (rgb or bgr)
  onnx_channels: rgb
  # onnx: input tensor layout (nchw or nhwc)
  onnx_layout: nchw
  # onnx: per-channel mean subtracted, 0-255 units, in the model's channel order
  onnx_mean: [127.5, 127.5, 127.5]
  # onnx: per-channel divisor applied after the mean
  onnx_std: [127.5, 127.5, 127.5]
  # onnx: name of the output tensor to read (null: the graph's output)
  onnx_output: null
  # onnx: alignment: arcface (5-point similarity to the ArcFace template), chip, box or none
  onnx_align: arcface

pca:
  # fit PCA on the training features (false: only power normalization + L2)
  enabled: true
  # PCA dimensions kept (null: every axis with non-zero variance)
  dims: null
  # divide each PCA axis by its standard deviation
  whiten: false
  # signed power normalization sign(x)|x|^alpha after PCA, then L2 (1 = no power step)
  power_alpha: 0.5
  # identity-supervised map after PCA, learned from every training photo and its rendered views as
  # samples of its subject (train-features, the manifest's subject column): wccn (within-class
  # covariance normalization), lda (wccn, then the between-class axes), or none
  supervised: none
  # wccn / lda: shrink the within-class covariance this far towards the identity (1: no effect)
  shrink: 0.5
  # lda: between-class axes kept (null: all)
  supervised_dims: null
