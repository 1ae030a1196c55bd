"""Pretrained metric networks in Flax (Inception-v3 for FID, AlexNet-LPIPS, MiDaS), each loading
user-supplied PyTorch weight files; nothing is downloaded."""
