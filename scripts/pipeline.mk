# A Makefile pipeline over one LFW-style dataset (images/<Name>/<Name>_NNNN.jpg + a pairs file):
#   make -f scripts/pipeline.mk DATA=/data/lfw/images PAIRS=/data/lfw/pairsDevTest.txt WORKERS=8
# Every step is resumable, so `make` after an interruption continues where it stopped; the
# stamp files only mark completed steps.
DATA     ?= $(error set DATA=folder of images)
PAIRS    ?= $(error set PAIRS=pairs file of the evaluation protocol)
OUT      ?= pipeline-out
WORKERS  ?= $(shell nproc)
RUN      := --workers $(WORKERS) --log-json

all: $(OUT)/evaluate.stamp

$(OUT)/manifest.txt:
	mkdir -p $(OUT)
	find $(DATA) -type f \( -iname '*.jpg' -o -iname '*.png' \) | sort > $@

$(OUT)/tables.stamp:
	facesynth bake --config configs/bake.yaml --out $(OUT)/tables && touch $@

$(OUT)/landmarks.stamp: $(OUT)/manifest.txt
	facesynth landmarks --config configs/landmarks.yaml --manifest $< --root $(DATA) --out $(OUT)/landmarks $(RUN) && touch $@

$(OUT)/render.stamp: $(OUT)/manifest.txt $(OUT)/landmarks.stamp $(OUT)/tables.stamp
	facesynth render --config configs/render.yaml --manifest $< --root $(DATA) --landmarks $(OUT)/landmarks \
	    --tables $(OUT)/tables --out $(OUT)/renders $(RUN) && touch $@

$(OUT)/evaluate.stamp: $(OUT)/render.stamp
	facesynth evaluate --config configs/evaluate.yaml --images $(DATA) --renders $(OUT)/renders \
	    --set evaluate.pairs=$(PAIRS) --set "evaluate.variants=[real, real+aligned, all]" \
	    --out $(OUT)/report $(RUN) && touch $@

.PHONY: all
