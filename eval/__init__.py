"""eval: ADD, ADD-S, recall, AUC, normal-angle metrics and mask IoU on BOP-format files."""
