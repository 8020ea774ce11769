# Paper Table Q2 entry: swap the frozen visual encoder (registry name) at its aligned input size; the data section
# follows the model's encoder (argument link), so this is the whole swap.
model:
  init_args: {wam: {encoder: vjepa2_1_vitl16, image_size: 224}}
