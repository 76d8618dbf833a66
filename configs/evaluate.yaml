# facesynth evaluate: verification (TAR@FAR, ROC, EER, AUC; LFW accuracy) and identification (CMC)
# of several pooling variants side by side (paper Table II/III).
#   facesynth evaluate --config configs/evaluate.yaml --out eval/ \
#       --set evaluate.pairs=../shared/faces/lfw-view1/pairsDevTest.txt
# The run section (workers, shards, resume) comes from the command line: --workers, --num-shards, ...

io:
  # output folder: report.json, report.md, roc.png, cmc.png, features/ (the cache)
  out: null
  # images of the protocol (LFW: <Name>/<Name>_NNNN.jpg, default images/ beside the pairs file;
  # IJB-A: the folder holding img/ and frame/, default the protocol folder)
  images: null
  # pairs protocol: manifest of the items (keys; TEMPLATE_ID / MEDIA_ID / SUBJECT_ID for templates)
  manifest: null
  # pairs protocol: folder manifest paths resolve against (null: the manifest's folder)
  root: null
  # landmarks of the real images: a `facesynth landmarks` output folder, one of its .npz files, or
  # a folder of .pts files; faces are aligned from them (images without: the detector chain)
  landmarks: null
  # render output folder(s) of the protocol's images (needed by variants with rendered views)
  renders: null
  # projection.npz from train-features (with evaluate.projection: model)
  model: null
  # yaw_model.npz from train-features (train.yaw_model: true): reads the |yaw| of photos without a
  # recorded pose from their embedding, for match: cross variants
  yaw_model: null
  # feature cache folder (null: <out>/features); reruns reuse or resume it (renders or landmarks
  # written again since get fresh features)
  cache: null

evaluate:
  # lfw (pairs.txt format), ijba (IJB-A / Janus CS2 split CSVs) or pairs (generic a,b,same CSV)
  protocol: lfw
  # lfw: pairsDevTest.txt (View 1) or pairs.txt (View 2, 10 folds); pairs: the a,b,same CSV
  pairs: null
  # lfw single-set files: auto (pairsDevTrain.txt beside pairsDevTest.txt chooses the threshold and
  # fits PCA), cv (10-fold cross validation inside the set) or a path to another pairs file;
  # pairs: auto / cv (accuracy by 10-fold cross validation inside the pairs) or an a,b,same CSV
  # over the manifests' keys whose best threshold is applied
  train_pairs: auto
  # ijba: protocol folder with split*/train_N.csv, verify_*_N.csv, search_*_N.csv (any depth)
  ijba_dir: null
  # ijba: split numbers to run (null: every split found)
  splits: null
  # pairs: manifest of training images for projection: fit
  train_manifest: null
  # pairs: a and b are item keys (key) or template ids (template)
  pairs_by: key
  # pooling variants side by side: view specs (real, aligned, renders, all, view-name patterns
  # joined by +) or {name: ..., views: ..., match: pool | pose | cross, fuse: mean | max,
  # weight: w, max_yaw: d} (match: pose compares each view with the other image's view of the
  # nearest pose and fuses the scores; match: cross scores photo vs photo plus 2w times the mean
  # of each photo vs the other image's render nearest its yaw, w default 0.25; max_yaw keeps only
  # the rendered views at most d degrees from frontal: {views: all, max_yaw: 30} pools the photo,
  # its aligned view and its 0/22-degree renders); rendered views need io.renders
  variants: [real]
  # similarity of two templates: cosine, or correlation (as in the paper)
  similarity: cosine
  # none: raw L2-normalized features (best measured with dlib-resnet: its features are already
  # metric-learned); fit: PCA + power normalization fitted on the protocol's training split (LFW:
  # DevTrain or the other folds; IJB-A: train_N); model: io.model from train-features.
  # The paper's recipe: --set evaluate.projection=fit --set evaluate.similarity=correlation
  projection: none
  # an image without any view of a variant uses all its views (counted) instead of losing its pairs
  view_fallback: true
  # false accept rates for TAR@FAR ("n/a" when there are fewer than 1/FAR impostor pairs)
  fars: [0.01, 0.001, 0.0001]
  # CMC ranks reported (the full curve is in report.json)
  ranks: [1, 5, 10]
  # write roc.png (log FAR axis) and cmc.png
  plots: true
  # title of the table and plots (null: protocol and pairs file)
  title: null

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
