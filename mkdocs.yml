site_name: nbsdmpc
docs_dir: docs
nav:
  - Home: index.md
  - Usage: usage.md
  - Scenario files: scenarios.md
  - Planners: planners.md
  - Planner settings: settings.md
  - Safety: safety.md
  - Results: results.md
  - Studies: studies.md
  - Robustness: robustness.md
  - Performance: performance.md
  - PettingZoo environment: env.md
  - Show export: export.md
  - Modules: modules.md
  - Development: development.md
