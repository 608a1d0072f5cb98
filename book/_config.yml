title: "CARRL: Certified Adversarial Robustness for Deep RL"
author: The carrl developers
copyright: "2026"
only_build_toc_files: true
execute:
  execute_notebooks: "off"
sphinx:
  config:
    html_show_copyright: false
    numfig: false  # our figure captions cite the paper's figure numbers; ours would clash
