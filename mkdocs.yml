site_name: selfsup_depth
site_description: Reusable self-supervised monocular depth components for endoscopy.
strict: true
theme:
  name: material
  features: [navigation.sections, content.code.copy]
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true
extra_javascript:
  # KaTeX 0.16 (MIT), bundled with its woff2 fonts so that formulas render offline.
  - javascripts/vendor/katex/katex.min.js
  - javascripts/vendor/katex/auto-render.min.js
  - javascripts/katex.js
extra_css:
  - javascripts/vendor/katex/katex.min.css
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_root_heading: true
            show_source: false
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
nav:
  - Home: index.md
  - Conventions: conventions.md
  - Architecture: architecture.md
  - Paper to code: paper_to_code.md
  - Protocols: protocols.md
  - Recipes:
      - Monodepth2: recipes/monodepth2.md
      - AF-SfMLearner: recipes/af_sfmlearner.md
      - M-DASS: recipes/mdass.md
      - Ablation (Table 2): recipes/ablation.md
      - Fidelity (every setting): recipes/fidelity.md
  - Guides:
      - Training: guides/training.md
      - The data path: guides/data_path.md
      - Evaluation: guides/evaluation.md
      - Robustness: guides/robustness.md
      - Prediction and 3D: guides/prediction.md
      - Visual results: guides/visual_results.md
      - Real data: guides/real_data.md
      - One video, one command (fit): guides/fit.md
      - Use a published model: guides/published_models.md
      - Foundation backbones: guides/foundation_models.md
      - Stereo and metric depth: guides/stereo.md
      - Deploy: guides/deploy.md
  - API:
      - Geometry: api/geometry.md
      - Warping (Eq. 1): api/warp.md
      - Metrics: api/metrics.md
      - Segmentation (NMF): api/segmentation.md
      - Augmentation: api/augment.md
      - Corruptions: api/corruptions.md
      - Losses: api/losses.md
      - Networks: api/networks.md
  - Data:
      - Datasets: data/datasets.md
      - Synthetic lumen: data/synthetic.md
  - Reliability: reliability.md
  - Benchmarks: benchmarks.md
  - Development log: development_log.md
