"""Code shared by every learned model (Γ, critic, transition, motion prior).

* `arrays` — `ModelInputError` and `check_array`, the boundary check of every model input;
* `standardize` — `Standardizer`, the per-column affine input/output scaling;
* `fitting` — `FitConfig`, `fit_network` (minibatch Adam with early stopping), seeding;
* `layers` — `mlp`, the ReLU head every network uses;
* `components` — one component's files (``component.json`` + ``weights.safetensors``), read
  and written with value checks;
* `schema` — the versioned on-disk format of components and model sets (pydantic);
* `setfiles` — a model set's folder: hashes over every file, atomic replace, provenance.

Nothing here imports torch at package import; `fitting` and `layers` do when imported.
"""
