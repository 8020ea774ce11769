# Paper Table Q2 entry: swap the frozen visual encoder (registry name) at its aligned input size; the data section
# follows the model's encoder (argument link), so this is the whole swap.
model:
  init_args: {wam: {encoder: dinov2_vitl14, image_size: 196}}
