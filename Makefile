# anytop — make build | make test | make demo | make bench
CARGO ?= cargo
OUT   ?= out
BIN   := target/release/anytop

.PHONY: build test demo bench clean data-shared

build:
	$(CARGO) build --release --workspace --bins

test:
	$(CARGO) test --release --workspace

# The main job on an embedded default: generate a small BVH corpus, preprocess it into the AnyTop
# representation, add topology-augmented variants, and say where everything is.
demo: build
	@rm -rf $(OUT)/demo
	@$(BIN) synth --out $(OUT)/demo/bvh
	@$(BIN) preprocess --input $(OUT)/demo/bvh --out $(OUT)/demo/dataset --quiet
	@$(BIN) augment --data $(OUT)/demo/dataset --out $(OUT)/demo/dataset-augmented --variants 3
	@echo
	@echo "demo outputs:"
	@echo "  generated BVH clips     $(OUT)/demo/bvh/"
	@echo "  processed dataset       $(OUT)/demo/dataset/ (dataset.json, skeletons/*, motions/*.npy)"
	@echo "  with augmented rigs     $(OUT)/demo/dataset-augmented/"

# Timings of the hot paths against the official implementation's numbers (see docs/benchmarks.md).
bench:
	$(CARGO) run --release --bin bench

# Preprocess the corpora beside the checkout (../shared/data) with their recipes.
data-shared: build
	@for c in truebones quaternius zeroad human; do \
	  $(BIN) preprocess --input ../shared/data/$$c --recipe data-recipes/$$c.json --out $(OUT)/data/$$c --quiet || exit 1; \
	done

clean:
	rm -rf $(OUT)
	$(CARGO) clean
