"""Layer 1, files: readers and writers of lab recordings (C3D, TRC, Lencioni .mat, OpenSim .mot
ground reactions), the records they produce (Trial, Rollout, ForcePlates), marker protocols
(Plug-in-Gait, ISB/CAST, gait2392) and force-plate decoding. The only place units and lab axes
are converted."""
