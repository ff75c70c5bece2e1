# Build the documentation: `make -C docs html` (strict: every warning is an error).
SPHINXBUILD ?= ../.venv/bin/python -m sphinx
SPHINXOPTS ?= -W --keep-going

.PHONY: html clean tutorial

html:
	$(SPHINXBUILD) $(SPHINXOPTS) -b html . _build/html

# Re-run the tutorial (a few seconds) and refresh its committed figures in _static/.
tutorial:
	cd .. && .venv/bin/python docs/tutorial_karate.py

clean:
	rm -rf _build
