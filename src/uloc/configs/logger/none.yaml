# no logger
{}
