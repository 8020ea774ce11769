"""The studies and their drivers, run as ``python -m experiments.<name>`` from the checkout: the demo (``demo``,
``demo_gen``), the encoder sweep and ablations (``sweep``, ``shift_sweep``), encoder pretraining
(``encoder_pretrain``, ``pretraining/``, ``video_corpus``) and LIBERO at CPU scale (``libero_cpu``).  They import
the library; nothing in ``vjepa_wam`` or ``data_prep`` imports them (``tests/test_layout.py``)."""
