# The paper's world: the one each policy was trained in, unchanged (circular trunks, a level
# drone over flat ground). The default, so every earlier figure stays reproducible.
{}
