"""The TAX-Pose network: DGCNN embeddings, cross-object Transformer, heads, weighted SVD."""
