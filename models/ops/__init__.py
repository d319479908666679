"""The exportable op layer: sparse convolution (``sparse``) and deformable convolution (``deform_conv``)."""
