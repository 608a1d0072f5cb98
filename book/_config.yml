title: "CARRL: Certified Adversarial Robustness for Deep RL"
author: The carrl authors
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
    nb_render_markdown_format: myst  # Markdown outputs as MyST: their tables and roles render
    html_static_path: ["_static"]
    html_css_files: ["carrl.css"]  # wider article, tables that scroll, figures that zoom
    html_js_files: ["carrl.js"]  # figures open at full size when clicked
    html_show_copyright: false
    numfig: false  # our figure captions cite the paper's figure numbers; ours would clash
    bibtex_default_style: plain
    html_context:  # a first visit's colour mode (none: the theme logs a console error, then auto)
      default_mode: auto
