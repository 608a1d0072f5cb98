title: "CARRL: Certified Adversarial Robustness for Deep RL"
author: The carrl developers
copyright: "2026"
only_build_toc_files: true
execute:
  execute_notebooks: "off"
parse:
  myst_enable_extensions:  # Jupyter Book's defaults, plus amsmath for the method's equations
    - amsmath
    - colon_fence
    - dollarmath
    - linkify
    - substitution
    - tasklist
bibtex_bibfiles:
  - references.bib
bibtex_reference_style: label  # numbered, like the bibliography's entries
sphinx:
  local_extensions:
    offline_mathjax: _ext  # MathJax served with the book when sphinx-mathjax-offline is installed
    no_figure_numbers: _ext  # numfig below, kept against sphinx_jupyterbook_latex
    single_scripts: _ext  # sphinx-thebe's inline script once per page (else a SyntaxError)
    rerun_viewer: _ext  # the rerun web viewer beside each page's recordings (rerun-viewer directive)
  config:
    html_show_copyright: false
    numfig: false  # our figure captions cite the paper's figure numbers; ours would clash
    bibtex_default_style: plain
    html_context:  # a first visit's colour mode (none: the theme logs a console error, then auto)
      default_mode: auto
