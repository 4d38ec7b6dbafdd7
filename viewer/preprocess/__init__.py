"""Out-of-core preprocessing: external sort, normalization (.ugn), metacells (.ugc), generated meshes."""
