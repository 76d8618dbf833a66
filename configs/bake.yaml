# facesynth bake: ray-cast generic 3D heads from fixed target poses into lookup tables.
#   facesynth bake --config configs/bake.yaml --out tables/
# Every key below is the default. The model frame is millimetres, y up, face towards +z.
# The default shapes come from the Surrey Face Model (downloaded on first use into
# $FACESYNTH_CACHE, or read from $FACESYNTH_MIRROR); it is free for non-commercial use only.

bake:
  shapes: 10               # generic SFM shapes: the mean + 9 deterministic samples (the paper uses ten)
  spread: 0.5              # sample spread in standard deviations of each PCA component (0 = all the mean;
                           # 0.5 keeps identity closer than 1.0 at every yaw, as many faces found)
  components: 10           # PCA components varied by the samples (the SFM has 63; the first 10 hold most variance)
  seed: 0                  # seed of the samples: the same seed gives the same shapes on every machine
  context: head+background # head+background: face stitched into a generic head, a back plane through the
                           # head (and a side plane on views turned 60 deg or more); face: the face alone
  ears: false              # give the generic head ears (off: the hair volume covers where they are)
  head_side: 1.0           # the side of the head behind a turned face takes the frontal view's band between the
                           # head's outline and the face (0: the true points, a horizontal smear)
  head_side_from: 35.0     # ... on views turned at least this far (degrees; with `temple` the 40-degree views too)
  head_side_texture: temple  # temple: each row's band once at the face, then the temple rows' band repeated (hair
                           # or skin: no ear, earring or collar repeated down the side of the head); mirror: each
                           # row's own band repeated from the face outward at the photo's own scale, mirrored at
                           # each end; stretch: spread once, 2-8x wider (horizontal streaks)
  hair: 16.0               # mm of hair volume around the generic skull, so that the photo's hair lands on the head
  belt: 20.0               # radius r (mm) of the soft blending belt between face and head (paper: 2 cm)
  size: [224, 224]         # output size [height, width] in pixels
  focal: 750.0             # target focal length in pixels (scale at the orbit centre: focal/distance px per mm)
  principal_point: null    # [cx, cy] in pixels; null = image centre ((width-1)/2, (height-1)/2)
  distance: 1000.0         # camera distance (mm) from the orbit centre, the same in every view
  center: [0.0, 6.0, -22.0]  # model point (mm) every view orbits and keeps at the principal point
                             # (centroid of the SFM mean's inner-face landmarks, near the nose bridge)
  poses:                   # target poses [yaw, pitch, roll] in degrees; yaw > 0 turns the face towards
    - [0, 0, 0]            # the image's right (showing the subject's right cheek), pitch > 0 looks down,
    - [22, 0, 0]           # roll > 0 is counter-clockwise; one side only: render mirrors inputs to it
    - [40, 0, 0]
    - [55, 0, 0]
    - [75, 0, 0]
  mesh: null               # your own generic shape instead of the SFM: PLY/OBJ face (or whole head) in the model frame
  landmarks: null          # landmark file of `mesh`: eos TOML mapping or 68 vertex indices in iBUG order (-1 = none)
  previews: true           # write previews/<table>.png and contact_sheet.png
  meshes_dir: null         # where the assembled heads go as PLY; null = $FACESYNTH_CACHE/heads/<config hash>
