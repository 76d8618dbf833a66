# A Makefile pipeline over one folder of face images (e.g. LFW: images/<Name>/<Name>_NNNN.jpg):
#   make -f scripts/pipeline.mk DATA=/data/faces WORKERS=16                    bake, landmarks, render
#   make -f scripts/pipeline.mk DATA=lfw/images PAIRS=lfw/pairsDevTest.txt     ... and evaluate
# Run it from any folder; DATA, PAIRS and OUT may be relative to it. Every step is resumable:
# `make` after an interruption continues where it stopped. The manifest is rebuilt on every
# run and replaced only when the images changed; then landmarks and render start over on the new
# manifest (their folders cannot resume another manifest), else they resume.
# Variables (defaults in brackets): DATA (required), PAIRS [none: no evaluate step],
# OUT [pipeline-out], WORKERS [all cores], CONFIGS [the configs/ beside this file],
# FACESYNTH [facesynth], BAKE_ARGS / LANDMARKS_ARGS / RENDER_ARGS / EVALUATE_ARGS [none].
HERE      := $(dir $(abspath $(lastword $(MAKEFILE_LIST))))
DATA      ?= $(error set DATA=folder of images)
OUT       ?= pipeline-out
PAIRS     ?=
WORKERS   ?= $(shell nproc)
CONFIGS   ?= $(HERE)../configs
FACESYNTH ?= facesynth
RUN       := --workers $(WORKERS) --log-json
DATA_DIR   = $(abspath $(DATA))
EXTENSIONS = -iname '*.jpg' -o -iname '*.jpeg' -o -iname '*.png' -o -iname '*.bmp' -o -iname '*.tif' \
             -o -iname '*.tiff' -o -iname '*.webp' -o -iname '*.ppm' -o -iname '*.pgm'

all: $(OUT)/render.stamp $(if $(PAIRS),$(OUT)/evaluate.stamp)

# image paths relative to DATA, sorted the same everywhere; the file changes only with the images
$(OUT)/manifest.txt: FORCE
	@mkdir -p $(OUT)
	@cd $(DATA_DIR) && find . -type f \( $(EXTENSIONS) \) | sed 's|^\./||' | LC_ALL=C sort > $(abspath $@).new
	@if cmp -s $@.new $@; then rm $@.new; else mv $@.new $@; echo "manifest: $$(wc -l < $@) images in $(DATA)"; fi

$(OUT)/tables.stamp: $(CONFIGS)/bake.yaml
	$(FACESYNTH) bake --config $< --out $(OUT)/tables $(BAKE_ARGS) && touch $@

# $(call fresh,FOLDER): --overwrite when FOLDER was made from another manifest (recorded first,
# so an interrupted start-over resumes as one)
fresh = $$(cmp -s $< $(1).manifest || { cp $< $(1).manifest; echo --overwrite; })

$(OUT)/landmarks.stamp: $(OUT)/manifest.txt $(CONFIGS)/landmarks.yaml
	$(FACESYNTH) landmarks --config $(CONFIGS)/landmarks.yaml --manifest $< --root $(DATA_DIR) \
	    --out $(OUT)/landmarks $(RUN) $(call fresh,$(OUT)/landmarks) $(LANDMARKS_ARGS) && touch $@

$(OUT)/render.stamp: $(OUT)/manifest.txt $(OUT)/landmarks.stamp $(OUT)/tables.stamp $(CONFIGS)/render.yaml
	$(FACESYNTH) render --config $(CONFIGS)/render.yaml --manifest $< --root $(DATA_DIR) \
	    --landmarks $(OUT)/landmarks --tables $(OUT)/tables --out $(OUT)/renders $(RUN) \
	    $(call fresh,$(OUT)/renders) $(RENDER_ARGS) && touch $@

$(OUT)/evaluate.stamp: $(OUT)/render.stamp $(CONFIGS)/evaluate.yaml
	$(FACESYNTH) evaluate --config $(CONFIGS)/evaluate.yaml --images $(DATA_DIR) --renders $(OUT)/renders \
	    --set evaluate.pairs=$(abspath $(PAIRS)) --set "evaluate.variants=[real, real+aligned, all]" \
	    --out $(OUT)/report $(RUN) $(EVALUATE_ARGS) && touch $@

FORCE:
.PHONY: all FORCE
