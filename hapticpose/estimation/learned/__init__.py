"""Code shared by every learned model (Γ, critic, transition, motion prior).

* `arrays` — `ModelInputError` and `check_array`, the boundary check of every model input;
* `standardize` — `Standardizer`, the per-column affine input/output scaling;
* `fitting` — `FitConfig`, `fit_network` (minibatch Adam with early stopping), seeding;
* `batched` — natively batched ensemble layers ((E, in, out) linear, MLP, LSTM) and the
  affine input layer every network starts with;
* `components` — one component's files (``component.json`` + ``weights.safetensors``), read
  and written with value checks, and `SavedComponent` (save / load of a model);
* `restack` — version 2's per-member weights into version 3's batched arrays;
* `schema` — the versioned on-disk format of components and model sets (pydantic);
* `setfiles` — a model set's folder: hashes over every file, atomic replace, provenance.

Nothing here imports torch at package import; `fitting` and `batched` do when imported.
"""
