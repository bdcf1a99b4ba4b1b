"""Layer 1, files: readers and writers of lab recordings (C3D, TRC, Lencioni .mat), the records
they produce (Trial, Rollout), marker protocols. The only place units and lab axes are converted."""
